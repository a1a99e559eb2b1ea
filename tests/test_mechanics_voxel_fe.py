"""The matrix-free voxel solver against independent answers.

The operator ``K x`` against the assembled ``warp.fem`` matrix (converted to SciPy) on random
models; the element stiffness against elasticity (rigid-body null space, the energy of a
uniform strain); the grid transfer (restriction is the prolongation's transpose, linear fields
are interpolated exactly); the multigrid's iteration count under refinement; Richardson's
extrapolation on an analytic sequence; bad input through the CLI.
"""

import json

import numpy as np
import pytest

from scaffold.mechanics import voxel_fe
from scaffold.mechanics.elasticity import _assemble, _to_scipy, compress
from scaffold.mechanics.materials import Material
from scaffold.mechanics.model import VoxelModel, thin_fraction
from scaffold.runtime.device import warp

wp = warp()
E_S = 1000.0
SOLID = Material(name="test", youngs_modulus_mpa=E_S, poisson_ratio=0.3)


def _grid_ids(model, mesh):
    nz, ny, nx = model.shape
    g = mesh.grid_index
    return (g[:, 2] * (ny + 1) + g[:, 1]) * (nx + 1) + g[:, 0]


def _random_model(seed, shape=(5, 4, 6), fill=0.8, two_phase=True):
    rng = np.random.default_rng(seed)
    solid = rng.random(shape) < fill
    stiffness = np.where(rng.random(shape) < 0.5, 1.0, 0.3) if two_phase else None
    return VoxelModel(solid=solid, voxel=0.3, stiffness=stiffness)


def _level(model, device, fixed=None):
    scale = model.solid * (1.0 if model.stiffness is None else model.stiffness)
    n = voxel_fe.node_count(model.shape)
    fixed = np.zeros(n, np.uint8) if fixed is None else fixed
    return voxel_fe.make_level(
        wp.array(scale.astype(np.float64), dtype=wp.float64, device=device),
        model.voxel,
        SOLID.lame_mpa,
        wp.array(fixed, dtype=wp.uint8, device=device),
    )


# ---------------------------------------------------------------- the element


def test_element_stiffness_is_elastic():
    ke = voxel_fe.element_stiffness(0.5, SOLID.lame_mpa)
    np.testing.assert_allclose(ke, ke.T, atol=1e-12 * np.abs(ke).max())
    w = np.linalg.eigvalsh(ke)
    # six rigid-body modes, the rest positive
    assert (np.abs(w[:6]) < 1e-10 * w.max()).all() and (w[6:] > 1e-3 * w.max()).all()
    # a uniform strain's energy is V eps : C eps (the trilinear element is exact for it)
    rng = np.random.default_rng(0)
    eps = rng.normal(size=(3, 3)) * 1e-3
    eps = 0.5 * (eps + eps.T)
    x = voxel_fe.corner_offsets() * 0.5
    u = (x @ eps.T).ravel()
    lam, mu = SOLID.lame_mpa
    energy = 0.5**3 * (lam * np.trace(eps) ** 2 + 2 * mu * np.sum(eps * eps))
    np.testing.assert_allclose(u @ ke @ u, energy, rtol=1e-12)


def test_uniform_stencil_sums_the_eight_voxels_blocks():
    blocks = voxel_fe.element_stiffness(1.0, SOLID.lame_mpa).reshape(8, 3, 8, 3)
    stencil = voxel_fe.uniform_stencil(blocks.transpose(0, 2, 1, 3))
    # a node inside a uniform region: its 27 couplings sum to zero (translations are free)
    np.testing.assert_allclose(stencil.sum(axis=0), 0.0, atol=1e-12 * E_S)
    # the centre block is 8 diagonal blocks of the element's corners
    np.testing.assert_allclose(
        stencil[13], sum(blocks[a, :, a, :] for a in range(8)), rtol=1e-14, atol=1e-12
    )


# ---------------------------------------------------------------- the operator


@pytest.mark.parametrize("seed", [0, 1])
def test_matrix_free_product_is_the_assembled_matrix(device, seed):
    """K x with no stored matrix equals warp.fem's assembled K (SciPy) times x, to rounding,
    on a random two-phase model (uniform and mixed neighbourhoods, holes, edges)."""
    model = _random_model(seed, fill=0.85)
    system = _assemble(model, SOLID, "cpu")
    K = _to_scipy(system.K).tocsr()
    ids = _grid_ids(model, system.mesh)
    level = _level(model, device)
    rng = np.random.default_rng(seed + 10)
    x = rng.standard_normal((len(ids), 3))
    grid = np.zeros((level.nodes, 3))
    grid[ids] = x
    y = wp.zeros(level.nodes, dtype=wp.vec3d, device=device)
    level.apply(wp.array(grid, dtype=wp.vec3d, device=device), y, masked=False)
    ref = (K @ x.ravel()).reshape(-1, 3)
    np.testing.assert_allclose(y.numpy()[ids], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    # nodes of the grid that touch no solid voxel get nothing
    outside = np.ones(level.nodes, bool)
    outside[ids] = False
    assert not y.numpy()[outside].any()
    # the block diagonal
    level.prepare_smoother(power_steps=0)
    blocks = K.toarray().reshape(len(ids), 3, len(ids), 3)
    diag = blocks[np.arange(len(ids)), :, np.arange(len(ids)), :]
    inv = np.linalg.inv(diag)
    np.testing.assert_allclose(
        level.dinv.numpy()[ids], inv, rtol=1e-10, atol=1e-12 * np.abs(inv).max()
    )


def test_masked_product_keeps_only_free_components(device):
    model = _random_model(3, two_phase=False, fill=1.0)
    n = voxel_fe.node_count(model.shape)
    rng = np.random.default_rng(4)
    fixed = rng.integers(0, 8, n).astype(np.uint8)
    level = _level(model, device, fixed)
    free = np.stack([(~fixed >> c) & 1 for c in range(3)], axis=1).astype(float)
    x = rng.standard_normal((n, 3)) * free
    y = wp.zeros(n, dtype=wp.vec3d, device=device)
    full = wp.zeros_like(y)
    xa = wp.array(x, dtype=wp.vec3d, device=device)
    level.apply(xa, y)
    level.apply(xa, full, masked=False)
    np.testing.assert_allclose(y.numpy(), full.numpy() * free, rtol=1e-14, atol=1e-14)


def test_restriction_is_the_transpose_of_an_exact_prolongation(device):
    from kernels.voxel_fe import prolong_add_kernel, restrict_kernel

    fine = _level(VoxelModel(solid=np.ones((3, 2, 5), bool), voxel=0.5), device)
    coarse = voxel_fe.coarser_level(fine, SOLID.lame_mpa)
    assert coarse.shape == (2, 1, 3)
    nz, ny, nx = fine.shape
    cz, cy, cx = coarse.shape
    P = np.zeros((3 * fine.nodes, 3 * coarse.nodes))
    for j in range(3 * coarse.nodes):
        e = np.zeros(3 * coarse.nodes)
        e[j] = 1.0
        out = wp.zeros(fine.nodes, dtype=wp.vec3d, device=device)
        wp.launch(
            prolong_add_kernel,
            dim=fine.node_shape,
            inputs=[
                wp.array(e.reshape(-1, 3), dtype=wp.vec3d, device=device),
                fine.free,
                cy,
                cx,
                ny,
                nx,
            ],
            outputs=[out],
            device=device,
        )
        P[:, j] = out.numpy().ravel()
    # a linear field on the coarse nodes is the same linear field on the fine nodes
    kc, jc, ic = np.meshgrid(*(np.arange(s + 1) for s in coarse.shape), indexing="ij")
    kf, jf, if_ = np.meshgrid(*(np.arange(s + 1) for s in fine.shape), indexing="ij")

    def linear(k, j, i, h):
        x = np.stack([i, j, k], axis=-1).reshape(-1, 3) * h
        return (x @ np.array([[1.0, 2.0, -1.0], [0.5, -3.0, 2.0], [4.0, 1.0, 0.25]])).ravel()

    # fine node f sits at coarse f / 2, clamped by the fine grid's end (odd counts)
    np.testing.assert_allclose(P @ linear(kc, jc, ic, 1.0), linear(kf, jf, if_, 0.5), atol=1e-12)
    r = np.random.default_rng(0).standard_normal((fine.nodes, 3))
    out = wp.zeros(coarse.nodes, dtype=wp.vec3d, device=device)
    wp.launch(
        restrict_kernel,
        dim=coarse.node_shape,
        inputs=[wp.array(r, dtype=wp.vec3d, device=device), coarse.free, nz, ny, nx, cy, cx],
        outputs=[out],
        device=device,
    )
    np.testing.assert_allclose(out.numpy().ravel(), P.T @ r.ravel(), rtol=1e-12, atol=1e-12)


def test_coarse_level_kernels_match_numpy(device):
    """The coarse level's stiffness (mean of the 8 children, 0 beyond the grid), its fixed bits
    (those of the fine nodes f with ceil(f / 2) on it), the active nodes and the dot product."""
    rng = np.random.default_rng(7)
    shape = (5, 4, 7)
    scale = np.where(rng.random(shape) < 0.6, rng.uniform(0.2, 2.0, shape), 0.0)
    n = voxel_fe.node_count(shape)
    fixed = np.where(rng.random(n) < 0.2, rng.integers(1, 8, n), 0).astype(np.uint8)
    fine = voxel_fe.make_level(
        wp.array(scale, dtype=wp.float64, device=device),
        0.5,
        SOLID.lame_mpa,
        wp.array(fixed, dtype=wp.uint8, device=device),
    )
    coarse = voxel_fe.coarser_level(fine, SOLID.lame_mpa)
    padded = np.zeros((6, 4, 8))
    padded[:5, :4, :7] = scale
    ref = padded.reshape(3, 2, 2, 2, 4, 2).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(coarse.scale.numpy(), ref, rtol=1e-15)
    assert coarse.voxel == 1.0
    # fixed bits: OR over fine nodes f with ceil(f / 2) = C, per axis
    grid = fixed.reshape(6, 5, 8)
    want = np.zeros((4, 3, 5), np.uint8)
    for k, j, i in np.ndindex(grid.shape):
        want[(k + 1) // 2, (j + 1) // 2, (i + 1) // 2] |= grid[k, j, i]
    np.testing.assert_array_equal(coarse.fixed.numpy().reshape(want.shape), want)
    # active: a node touching a voxel of nonzero scale; free = active and not fixed
    touch = np.zeros((4, 3, 5), bool)
    for dz, dy, dx in np.ndindex(2, 2, 2):
        touch[dz : dz + 3, dy : dy + 2, dx : dx + 4] |= ref > 0
    free = np.where(touch, 7 & ~want, 0).astype(np.uint8)
    np.testing.assert_array_equal(coarse.free.numpy().reshape(free.shape), free)
    a = rng.standard_normal((n, 3))
    b = rng.standard_normal((n, 3))
    got = voxel_fe.dot(
        wp.array(a, dtype=wp.vec3d, device=device), wp.array(b, dtype=wp.vec3d, device=device)
    )
    np.testing.assert_allclose(got, np.sum(a * b), rtol=1e-12)


# ---------------------------------------------------------------- solves


def test_solid_block_with_every_matrix_free_solver(device):
    model = VoxelModel(solid=np.ones((9, 6, 7), bool), voxel=0.25)
    for solver in voxel_fe.SOLVERS:
        r = compress(model, SOLID, axis="z", device=device, solver=solver, tol=1e-10)
        assert r.solver == solver
        np.testing.assert_allclose(r.youngs_modulus_mpa, E_S, rtol=1e-8)
        np.testing.assert_allclose(r.von_mises_mpa, E_S * 0.01, rtol=1e-6)


def test_thin_plate_whose_grid_cannot_be_halved_further(device, monkeypatch):
    """A plate 2 voxels thick: one coarsening leaves 1 voxel across, more nodes than the
    factorisation takes (its limit lowered here to keep the test small), so the coarsest level
    is smoothed instead of solved; the answer is still exact, in more iterations."""
    model = VoxelModel(solid=np.ones((2, 24, 48), bool), voxel=0.1)
    exact = compress(model, SOLID, axis="x", device=device, tol=1e-10)
    monkeypatch.setattr(voxel_fe, "DENSE_LIMIT", 500)
    smoothed = compress(model, SOLID, axis="x", device=device, tol=1e-10)
    assert exact.multigrid_levels == smoothed.multigrid_levels == 2
    assert smoothed.iterations > exact.iterations
    for r in (exact, smoothed):
        np.testing.assert_allclose(r.youngs_modulus_mpa, E_S, rtol=1e-8)


def test_two_phase_gyroid_agrees_with_the_assembled_reference(device):
    """A two-phase porous model (the stiffness multiplier changes inside the solid): the
    matrix-free multigrid solve matches PyAMG on the assembled matrix to 1e-7."""
    from scaffold.design.specs import Lattice
    from scaffold.mechanics.model import voxelize_unit_cell

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.6, cell_size=1.0)
    cell = voxelize_unit_cell(lattice, voxels_per_cell=12)
    solid = np.concatenate([cell.solid] * 2, axis=2)
    stiffness = np.ones(solid.shape)
    stiffness[:, :, 12:] = 0.2
    model = VoxelModel(solid=solid, voxel=1 / 12, stiffness=stiffness)
    ref = compress(model, SOLID, axis="x", solver="amg-cg", tol=1e-11)
    mf = compress(model, SOLID, axis="x", device=device, tol=1e-11)
    assert mf.solver == "mg-cg"
    np.testing.assert_allclose(mf.youngs_modulus_mpa, ref.youngs_modulus_mpa, rtol=1e-7)
    np.testing.assert_allclose(mf.reaction_force_n, ref.reaction_force_n, rtol=1e-7)
    np.testing.assert_allclose(mf.von_mises_mpa, ref.von_mises_mpa, rtol=1e-5, atol=1e-7 * E_S)


def _gyroid_block(per_cell):
    from scaffold.design.specs import Domain, Lattice
    from scaffold.mechanics.model import voxelize_design

    lattice = Lattice(surface="gyroid", kind="network", porosity=0.7, cell_size=1.0)
    return voxelize_design(lattice, Domain.box(1.5, 1.5, 1.5), voxel=1.0 / per_cell)


def test_multigrid_iterations_stay_flat_under_refinement():
    """The same gyroid part at 12 and 24 voxels per cell (8x the voxels, one more level): the
    multigrid's CG iterations grow by less than 1.5x (29 and 29 when written; block-Jacobi
    needs 721 at the coarser one, see the agreement test in test_mechanics.py)."""
    coarse, fine = _gyroid_block(12), _gyroid_block(24)
    mg = [compress(m, SOLID, solver="mg-cg") for m in (coarse, fine)]
    assert mg[1].multigrid_levels == mg[0].multigrid_levels + 1
    assert mg[1].iterations <= 1.5 * mg[0].iterations
    assert mg[1].iterations < 40
    # the same part, a finer staircase: the modulus moves by a few percent, not more
    np.testing.assert_allclose(mg[1].youngs_modulus_mpa, mg[0].youngs_modulus_mpa, rtol=0.15)


# ---------------------------------------------------------------- convergence


def test_richardson_recovers_an_analytic_limit_and_order():
    from scaffold.mechanics.convergence import richardson

    h = np.array([0.1, 0.125, 0.15625])
    limit, error, order = richardson(h, 50.0 + 40.0 * h**1.5)
    assert order == pytest.approx(1.5, rel=1e-9)
    assert limit == pytest.approx(50.0, rel=1e-12)
    assert error == pytest.approx(40.0 * 0.1**1.5, rel=1e-9)
    # two sizes: order 1 assumed
    limit, error, order = richardson(h[:2], 50.0 + 40.0 * h[:2])
    assert (order, limit) == (1.0, pytest.approx(50.0))
    # not monotone: no order, the spread as the error
    limit, error, order = richardson(h, [60.0, 58.0, 61.0])
    assert order is None and limit == 60.0 and error == 3.0
    with pytest.raises(ValueError, match="geometric progression"):
        richardson([0.1, 0.2, 0.25], [1.0, 2.0, 3.0])


def test_converge_on_a_stepped_bar_brackets_the_limit():
    """A block under a column, nested voxels 1/8, 1/4, 1/2 mm: the moduli fall monotonically
    (minimum potential energy); the extrapolated limit lies below the finest and within the
    stated error of it."""
    from scaffold.mechanics.convergence import converge

    def bar(h):
        r = round(1 / h)
        s = np.zeros((4 * r, 2 * r, 2 * r), bool)
        s[: 2 * r] = True
        s[2 * r :, :r, :r] = True
        return VoxelModel(solid=s, voxel=1.0 / r)

    c = converge(bar, 0.125, SOLID, ratio=2.0, axis="z")
    e = c.moduli_mpa
    assert e[0] < e[1] < e[2]
    assert c.order is not None and 0.5 <= c.order <= 4
    assert c.extrapolated_mpa < e[0]
    assert e[0] - c.extrapolated_mpa == pytest.approx(c.error_mpa)
    assert c.relative_error < 0.02


# ---------------------------------------------------------------- bad input


def test_thin_fraction_counts_walls_under_two_voxels():
    assert thin_fraction(np.ones((4, 4, 4), bool)) == 0.0
    plate = np.zeros((6, 6, 6), bool)
    plate[2] = True
    assert thin_fraction(plate) == 1.0
    plate[3] = True
    assert thin_fraction(plate) == 0.0


def test_walls_one_voxel_thick_warn_that_stiffness_is_unresolved():
    solid = np.zeros((8, 6, 6), bool)
    solid[:, 2, :] = True  # a wall 1 voxel thick through the box
    with pytest.warns(UserWarning, match="100% of the solid is under 2 voxels across"):
        compress(VoxelModel(solid=solid, voxel=0.5), SOLID, axis="z")


def test_too_big_for_memory_says_what_would_fit():
    with pytest.raises(ValueError, match=r"needs about .* GB .* use --voxel 0\.\d+ or coarser"):
        voxel_fe.check_memory((200, 200, 200), 0.05, "cpu", limit_bytes=10**8)
    voxel_fe.check_memory((20, 20, 20), 0.05, "cpu", limit_bytes=10**8)


def test_a_model_too_big_is_refused_before_solving(tmp_path, capsys, monkeypatch):
    import scaffold.runtime.device

    monkeypatch.setattr(scaffold.runtime.device, "available_memory_bytes", lambda: 10**6)
    model = VoxelModel(solid=np.ones((20, 20, 20), bool), voxel=0.1)
    with pytest.raises(
        ValueError, match=r"9,261 grid nodes needs about 0\.0 GB .* 0\.0 GB is free"
    ):
        compress(model, SOLID)
    np.save(tmp_path / "v.npy", model.solid)
    report = tmp_path / "r.json"
    assert _run([str(tmp_path / "v.npy"), "--voxel", "0.1", "--report", str(report)]) == 2
    err = capsys.readouterr().err
    assert "use --voxel 0.169 or coarser" in err and err.count("\n") == 1
    assert not report.exists()


def _run(argv):
    from scaffold.cli import main

    return main(["mechanics", *argv])


def test_cli_default_is_matrix_free_and_reports_it(tmp_path, capsys):
    np.save(tmp_path / "v.npy", np.ones((6, 4, 4), bool))
    base = [str(tmp_path / "v.npy"), "--voxel", "0.5", "--material", "E=2000,nu=0.25", "--json"]
    assert _run(base) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["solver"]["name"] == "mg-cg" and r["solver"]["multigrid_levels"] == 1
    np.testing.assert_allclose(r["youngs_modulus_mpa"], 2000.0, rtol=1e-6)
    assert _run([*base, "--solver", "amg-cg"]) == 0
    ref = json.loads(capsys.readouterr().out)
    assert ref["solver"]["name"] == "amg-cg" and "multigrid_levels" not in ref["solver"]
    np.testing.assert_allclose(r["strain_energy_mj"], ref["strain_energy_mj"], rtol=1e-6)


def test_cli_converge_reports_the_extrapolated_modulus(tmp_path, capsys):
    import trimesh

    path = tmp_path / "bar.stl"
    trimesh.creation.box(extents=(2.0, 2.0, 4.0)).export(path)
    assert _run([str(path), "--voxel", "0.25", "--converge", "--material", "PCL"]) == 0
    out = capsys.readouterr().out
    assert "convergence: E = 330.0, 330.0, 330.0 MPa at voxels 0.25, 0.3125, 0.3906 mm" in out
    assert _run([str(path), "--voxel", "0.25", "--converge", "--json", "-q"]) == 0
    c = json.loads(capsys.readouterr().out)["convergence"]
    assert len(c["voxels_mm"]) == 3 and c["error_mpa"] < 1e-6 * c["extrapolated_mpa"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--material", "E=100,nu=0.5"], "outside (-1, 0.49]"),
        (["--material", "E=-3,nu=0.3"], "is not a material's"),
        (["--converge"], "--converge rebuilds the model at coarser voxels"),
        (["--converge", "--periodic"], "--converge checks a compression test; drop --periodic"),
        (["--periodic", "--solver", "mg-cg"], "periodic homogenisation solves the assembled"),
    ],
)
def test_cli_bad_input_is_one_line_and_no_file(tmp_path, capsys, argv, message):
    np.save(tmp_path / "v.npy", np.ones((4, 4, 4), bool))
    report = tmp_path / "r.json"
    rc = _run([str(tmp_path / "v.npy"), "--voxel", "0.5", "--report", str(report), *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not report.exists()


def test_cli_no_load_path_is_refused(tmp_path, capsys):
    solid = np.zeros((8, 6, 6), bool)
    solid[:4] = True  # a slab in the lower half: nothing reaches the top platen
    np.save(tmp_path / "v.npy", solid)
    assert _run([str(tmp_path / "v.npy"), "--voxel", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "no material path along z" in err and "Traceback" not in err
