"""Linear elasticity of a voxel model: compression between platens, periodic homogenisation.

A compression is solved matrix-free by default (``mg-cg``, :mod:`scaffold.mechanics.voxel_fe`:
the same element, nodes and boundary conditions, no stored matrix). What follows describes the
assembled system, which stays the reference (``amg-cg``, ``scipy-cg``, ``warp-cg``) and
solves the periodic cells.

Discretisation: every solid voxel is a trilinear (Q1) hexahedron of a ``fem.Hexmesh``; void
voxels are *left out* of the geometry (no soft filler), so the stiffness matrix is exactly that
of the solid. The price: a piece not face-connected to the rest would float freely and make the
system singular, so such designs are refused with a clear error (or, on request, the loose
pieces are dropped). Displacements in mm, moduli in MPa, so stresses are MPa, forces N and
energies mJ. Assembly and the stress recovery run on the device the arrays are on; the linear
solve is conjugate gradients (:data:`SOLVERS`): Warp's own on CUDA, SciPy's on the CPU with
PyAMG's smoothed-aggregation multigrid (rigid-body modes as near-null space) as preconditioner.

Two analyses:

* :func:`compress` -- a uniaxial test between frictionless platens: the normal displacement is
  prescribed on the two faces of the model's box normal to the axis (``-strain * L`` on the top,
  0 at the bottom), the faces slide freely, and two bottom nodes are pinned laterally to remove
  the rigid in-plane motions (they carry no load: the platens exert no lateral force). The
  apparent modulus is ``E = F / (A * strain)`` with ``F`` the summed reaction on the top platen
  and ``A`` the envelope's mean section (envelope volume / length along the axis).
* :func:`homogenize` -- one periodic unit cell under the six unit macroscopic strains, with
  periodic fluctuations (opposite faces' nodes tied); the homogenised stiffness is
  ``C_ij = u_i . K u_j / V`` (Hill-Mandel), V the cell's volume.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scaffold.mechanics.materials import Material
from scaffold.mechanics.model import THIN_WARN_FRACTION, VoxelModel, thin_fraction

AXES = {"x": 0, "y": 1, "z": 2}
"""Load axes -> component index in (x, y, z)."""
LOADS = {"compression": -1.0, "tension": 1.0}
"""Load kinds -> sign of the prescribed top displacement."""
MAX_STRAIN = 0.05
"""Largest applied strain accepted: beyond a few percent linear elasticity is no guide."""
BYTES_PER_NODE = 12000
"""Peak memory per mesh node (matrix, its projected and SciPy copies, solver vectors), for the
check; measured ~11 kB per node on the CPU (``bench/RESULTS.md``)."""
VOIGT = ("xx", "yy", "zz", "yz", "xz", "xy")
"""Voigt order of stresses and (engineering) strains."""


@dataclass(frozen=True, eq=False)
class HexMesh:
    """Solid voxels as hexahedra.

    Attributes
    ----------
    hexes : (C, 8) int32
        Vertex indices, bottom face counter-clockwise then top face (VTK order).
    positions : (N, 3) float64 [mm]
        Node positions (x, y, z).
    grid_index : (N, 3) int64
        Node indices on the voxel-corner grid, ``(i_x, j_y, k_z)``.
    cells : (C, 3) int64
        The voxel ``[z, y, x]`` of each hexahedron.
    """

    hexes: np.ndarray
    positions: np.ndarray
    grid_index: np.ndarray
    cells: np.ndarray


_CORNERS = ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1))


def hex_mesh(model: VoxelModel) -> HexMesh:
    """Hexahedra of the solid voxels of ``model``, sharing nodes between neighbours."""
    nz, ny, nx = model.shape
    cz, cy, cx = np.nonzero(model.solid)
    corner_id = np.stack(
        [((cz + dz) * (ny + 1) + (cy + dy)) * (nx + 1) + (cx + dx) for dx, dy, dz in _CORNERS],
        axis=1,
    )
    used, inverse = np.unique(corner_id, return_inverse=True)
    hexes = inverse.reshape(corner_id.shape).astype(np.int32)
    kz, rest = np.divmod(used, (ny + 1) * (nx + 1))
    jy, ix = np.divmod(rest, nx + 1)
    grid_index = np.stack([ix, jy, kz], axis=1)
    positions = grid_index * model.voxel + np.asarray(model.origin)
    return HexMesh(
        hexes=hexes,
        positions=positions,
        grid_index=grid_index,
        cells=np.stack([cz, cy, cx], axis=1),
    )


# ---------------------------------------------------------------- linear solvers (a registry)


def _solve_warp(A, b, x, *, tol: float, max_iter: int, positions=None) -> tuple[int, float]:
    """Warp's CG (``warp.optim.linear.cg``) with a diagonal preconditioner, on A's device."""
    from warp.optim.linear import cg, preconditioner

    from scaffold.runtime.device import warp

    wp = warp()
    end_iter, _err, _atol = cg(
        A, b, x, tol=tol, maxiter=max_iter, M=preconditioner(A, "diag"), check_every=10
    )
    if isinstance(end_iter, wp.array):  # captured in a CUDA graph: counters stay on the device
        end_iter = end_iter.numpy()[0]
    # convergence is judged on the true residual, computed the same way for every solver
    return int(end_iter), _relative_residual(A, b, x)


def _solve_scipy(A, b, x, *, tol: float, max_iter: int, positions=None) -> tuple[int, float]:
    """SciPy's CG on the host with a block-Jacobi (3 x 3 node blocks) preconditioner."""
    import scipy.sparse as ss
    import scipy.sparse.linalg as sla
    from threadpoolctl import threadpool_limits

    nnz = A.nnz_sync()
    offsets = A.offsets.numpy()[: A.nrow + 1]
    columns = A.columns.numpy()[:nnz]
    values = A.values.numpy()[:nnz]
    n = A.nrow
    M = ss.bsr_matrix((values, columns, offsets), shape=(3 * n, 3 * A.ncol))
    rows = np.repeat(np.arange(n), np.diff(offsets))
    on_diag = rows == columns
    diag = np.zeros((n, 3, 3))
    diag[rows[on_diag]] = values[on_diag]
    inv = np.linalg.inv(diag)
    pre = sla.LinearOperator(
        M.shape, matvec=lambda r: np.einsum("nij,nj->ni", inv, r.reshape(-1, 3)).ravel()
    )
    count = [0]

    def step(_):
        count[0] += 1

    # BLAS threads fight over the dot products of a CG on a few cores (3x slower on 2 cores).
    with threadpool_limits(limits=1, user_api="blas"):
        sol, _info = sla.cg(
            M.tocsr(),
            b.numpy().ravel(),
            x0=x.numpy().ravel(),
            rtol=tol,
            atol=0.0,
            maxiter=max_iter,
            M=pre,
            callback=step,
        )
    x.assign(sol.reshape(-1, 3))
    return count[0], _relative_residual(A, b, x)


_AMG_HIERARCHIES = weakref.WeakKeyDictionary()
"""Multigrid hierarchy per matrix, kept while the matrix lives (same system, several loads)."""


def _solve_amg(A, b, x, *, tol: float, max_iter: int, positions=None) -> tuple[int, float]:
    """SciPy's CG preconditioned by PyAMG's smoothed aggregation (rigid-body near-null space)."""
    import pyamg
    import scipy.sparse.linalg as sla
    from threadpoolctl import threadpool_limits

    M = _to_scipy(A).tocsr()  # the hierarchy is reused while A lives (six homogenisation solves)
    n = A.nrow
    B = np.zeros((3 * n, 6))
    if positions is None:
        raise ValueError("the amg-cg solver needs the node positions (rigid-body modes)")
    p = positions - positions.mean(axis=0)
    for c in range(3):
        B[c::3, c] = 1.0  # translations
    # rotations about x, y, z: u = w x p
    B[1::3, 3], B[2::3, 3] = -p[:, 2], p[:, 1]
    B[0::3, 4], B[2::3, 4] = p[:, 2], -p[:, 0]
    B[0::3, 5], B[1::3, 5] = -p[:, 1], p[:, 0]
    count = [0]

    def step(_):
        count[0] += 1

    with threadpool_limits(limits=1, user_api="blas"):
        ml = _AMG_HIERARCHIES.get(A)
        if ml is None:
            # improve_candidates=None: the default's candidate smoothing doubles the setup and
            # the V-cycle cost for a few iterations fewer
            ml = pyamg.smoothed_aggregation_solver(M, B=B, max_coarse=300, improve_candidates=None)
            _AMG_HIERARCHIES[A] = ml
        sol, _info = sla.cg(
            M,
            b.numpy().ravel(),
            x0=x.numpy().ravel(),
            rtol=tol,
            atol=0.0,
            maxiter=max_iter,
            M=ml.aspreconditioner(cycle="V"),
            callback=step,
        )
    x.assign(sol.reshape(-1, 3))
    return count[0], _relative_residual(A, b, x)


def _to_scipy(A):
    import scipy.sparse as ss

    nnz = A.nnz_sync()
    return ss.bsr_matrix(
        (A.values.numpy()[:nnz], A.columns.numpy()[:nnz], A.offsets.numpy()[: A.nrow + 1]),
        shape=(3 * A.nrow, 3 * A.ncol),
    )


SOLVERS = {"warp-cg": _solve_warp, "scipy-cg": _solve_scipy, "amg-cg": _solve_amg}
"""Linear solvers: name -> function(A, b, x, tol=, max_iter=, positions=) -> (iterations,
residual). ``warp-cg`` runs on the arrays' device; the SciPy ones on the host."""


ASSEMBLED_SOLVERS = tuple(SOLVERS)
"""Solvers of the assembled ``warp.fem`` matrix (the reference; periodic homogenisation)."""


def compression_solvers() -> tuple[str, ...]:
    """Every solver :func:`compress` takes: the matrix-free ones first, then the assembled."""
    from scaffold.mechanics.voxel_fe import SOLVERS as MATRIX_FREE

    return (*MATRIX_FREE, *ASSEMBLED_SOLVERS)


def default_solver(device: str) -> str:
    """``'mg-cg'`` on every device: matrix-free CG with a geometric-multigrid preconditioner.

    The assembled solvers stay as the reference: ``amg-cg`` on the CPU (SciPy's CG with PyAMG,
    ~30 iterations, ~11 kB per node) and ``warp-cg`` on CUDA (Warp's Jacobi CG; its tile-kernel
    dot products cost ~20 ms each on the CPU, ``bench/RESULTS.md``).
    """
    return "mg-cg"


def _relative_residual(A, b, x) -> float:
    import warp.sparse as sp

    from scaffold.runtime.device import warp

    r = b.numpy().copy()
    ax = warp().empty_like(x)
    sp.bsr_mv(A, x, ax, alpha=1.0, beta=0.0)
    r -= ax.numpy()
    norm_b = float(np.linalg.norm(b.numpy()))
    return float(np.linalg.norm(r)) / norm_b if norm_b > 0 else float(np.linalg.norm(r))


def _run_solver(name, A, b, x, *, tol, max_iter, positions=None):
    try:
        solve = SOLVERS[name]
    except KeyError:
        raise ValueError(f"unknown solver {name!r}; valid: {', '.join(SOLVERS)}") from None
    iterations, residual = solve(A, b, x, tol=tol, max_iter=max_iter, positions=positions)
    if not np.isfinite(residual) or residual > 100 * tol:
        raise ValueError(
            f"the {name} solver did not converge in {iterations} iterations (relative residual "
            f"{residual:.1e}, wanted {tol:.0e}); the design may hang together by a thread: "
            "try a finer --voxel or a larger --max-iter"
        )
    return iterations, residual


# ---------------------------------------------------------------- assembly


@dataclass(eq=False)
class _System:
    mesh: HexMesh
    geometry: object
    space: object
    K: object
    scale: object
    lame: object
    device: str
    timings: dict = field(default_factory=dict)


def check_memory(nodes: int, *, limit_bytes: int | None = None) -> None:
    """Refuse a model whose estimated peak memory exceeds what is available."""
    from scaffold.runtime.device import available_memory_bytes

    need = nodes * BYTES_PER_NODE
    have = available_memory_bytes() if limit_bytes is None else limit_bytes
    if need > have:
        raise ValueError(
            f"a model of {nodes:,} nodes needs about {need / 1e9:.1f} GB, only "
            f"{have / 1e9:.1f} GB is available: use a coarser --voxel"
        )


def _assemble(model: VoxelModel, material: Material, device: str) -> _System:
    import warp.fem as fem

    from kernels.mechanics import elasticity_form
    from scaffold.runtime.device import resolve_device, warp

    wp = warp()
    dev = resolve_device(device)
    t = time.perf_counter()
    mesh = hex_mesh(model)
    check_memory(len(mesh.positions))
    geometry = fem.Hexmesh(
        wp.array(mesh.hexes, dtype=int, device=dev),
        wp.array(mesh.positions, dtype=wp.vec3d, device=dev),
        assume_parallelepiped_cells=True,
    )
    space = fem.make_polynomial_space(geometry, degree=1, dtype=wp.vec3d)
    if space.node_count() != len(mesh.positions):
        raise RuntimeError("warp.fem numbered the Q1 nodes unlike the mesh vertices")
    cells = fem.Cells(geometry)
    lam, mu = material.lame_mpa
    lame = wp.vec2d(lam, mu)
    scale = fem.make_polynomial_space(geometry, degree=0, dtype=wp.float64).make_field()
    c = mesh.cells
    per_cell = (
        np.ones(len(c)) if model.stiffness is None else model.stiffness[c[:, 0], c[:, 1], c[:, 2]]
    )
    scale.dof_values = wp.array(per_cell, dtype=wp.float64, device=dev)
    K = fem.integrate(
        elasticity_form,
        fields={
            "u": fem.make_trial(space, domain=cells),
            "v": fem.make_test(space, domain=cells),
            "scale": scale,
        },
        values={"lame": lame},
        output_dtype=wp.float64,
    )
    wp.synchronize_device(dev)
    system = _System(
        mesh=mesh, geometry=geometry, space=space, K=K, scale=scale, lame=lame, device=dev
    )
    system.timings["assemble"] = time.perf_counter() - t
    return system


def _cell_von_mises(system: _System, displacement) -> np.ndarray:
    """Von Mises stress at each hexahedron's centre, (C,) float64 [MPa]."""
    import warp.fem as fem

    from kernels.mechanics import von_mises_integrand
    from scaffold.runtime.device import warp

    wp = warp()
    u = system.space.make_field()
    u.dof_values = displacement
    vm = fem.make_polynomial_space(system.geometry, degree=0, dtype=wp.float64).make_field()
    fem.interpolate(
        von_mises_integrand,
        dest=vm,
        fields={"u": u, "scale": system.scale},
        values={"lame": system.lame},
    )
    return vm.dof_values.numpy()


# ---------------------------------------------------------------- compression between platens


@dataclass(frozen=True, eq=False)
class Compression:
    """Result of :func:`compress`.

    Attributes
    ----------
    axis : {'x', 'y', 'z'}
    load : {'compression', 'tension'}
    strain : float
        Applied nominal strain (positive number).
    youngs_modulus_mpa : float [MPa]
        Apparent modulus along the axis, ``F / (A strain)``.
    reaction_force_n : float [N]
        Magnitude of the summed platen reaction.
    relative_density : float
    section_area_mm2 : float [mm^2]
        Envelope's mean section normal to the axis.
    length_mm : float [mm]
        Distance between the platens.
    strain_energy_mj : float [mJ]
        ``u . K u / 2``.
    von_mises_mpa : (C,) float64 [MPa]
        Von Mises stress at the centre of each solid voxel (order of ``mesh.cells``).
    displacement_mm : (N, 3) float64 [mm]
    mesh : HexMesh
    shape : (3,) int
        Voxel model shape ``(nz, ny, nx)``.
    iterations : int
    residual : float
        Relative residual of the linear solve.
    solver, device : str
    timings_s : dict
    multigrid_levels : int
        Levels of the geometric multigrid (``mg-cg``); 0 for the other solvers.
    """

    axis: str
    load: str
    strain: float
    youngs_modulus_mpa: float
    reaction_force_n: float
    relative_density: float
    section_area_mm2: float
    length_mm: float
    strain_energy_mj: float
    von_mises_mpa: np.ndarray = field(repr=False)
    displacement_mm: np.ndarray = field(repr=False)
    mesh: HexMesh = field(repr=False)
    shape: tuple = ()
    iterations: int = 0
    residual: float = 0.0
    solver: str = ""
    device: str = "cpu"
    timings_s: dict = field(default_factory=dict)
    multigrid_levels: int = 0

    def von_mises_volume(self) -> np.ndarray:
        """Von Mises stress as a volume, (nz, ny, nx) float32 [MPa], NaN in void voxels."""
        out = np.full(self.shape, np.nan, dtype=np.float32)
        c = self.mesh.cells
        out[c[:, 0], c[:, 1], c[:, 2]] = self.von_mises_mpa
        return out

    def stress_statistics(self) -> dict:
        """Max, mean and 50/90/95/99th percentiles of the voxel von Mises stress, MPa."""
        vm = self.von_mises_mpa
        p = np.percentile(vm, [50, 90, 95, 99])
        return {
            "von_mises_max_mpa": float(vm.max()),
            "von_mises_mean_mpa": float(vm.mean()),
            "von_mises_p50_mpa": float(p[0]),
            "von_mises_p90_mpa": float(p[1]),
            "von_mises_p95_mpa": float(p[2]),
            "von_mises_p99_mpa": float(p[3]),
        }


def check_load_path(model: VoxelModel, axis: str, *, drop_islands: bool = False) -> np.ndarray:
    """The solid that carries a load along ``axis``, or a ``ValueError`` saying why none does.

    The solid must be one face-connected piece reaching both faces of the box normal to
    ``axis``. With ``drop_islands`` pieces other than the largest such one are removed.

    Returns
    -------
    solid : (nz, ny, nx) bool
    """
    from scipy import ndimage

    a = _axis(axis)
    array_axis = 2 - a
    labels, n = ndimage.label(model.solid)
    bottom = np.take(labels, 0, axis=array_axis)
    top = np.take(labels, -1, axis=array_axis)
    spanning = np.intersect1d(bottom[bottom > 0], top[top > 0])
    length = model.shape[array_axis] * model.voxel
    if not len(spanning):
        raise ValueError(
            f"no material path along {axis}: none of the {n} solid piece(s) reaches from the "
            f"{axis} = 0 face to the {axis} = {length:g} mm face, so a load along {axis} has "
            "nothing to go through"
        )
    if n == 1:
        return model.solid
    sizes = np.bincount(labels.ravel())
    main = int(spanning[np.argmax(sizes[spanning])])
    if not drop_islands:
        loose = 1.0 - sizes[main] / sizes[1:].sum()
        raise ValueError(
            f"the design is disconnected: {n - 1} floating solid piece(s) ({100 * loose:.1f}% "
            "of the solid) are not face-connected to the main body and would make the "
            "stiffness matrix singular; remove them (scaffold generate does by default) or "
            "pass --drop-islands"
        )
    return labels == main


def _axis(axis: str) -> int:
    try:
        return AXES[str(axis).lower()]
    except KeyError:
        raise ValueError(f"unknown load axis {axis!r}; valid: {', '.join(AXES)}") from None


def compress(
    model: VoxelModel,
    material: Material,
    *,
    axis: str = "z",
    strain: float = 0.01,
    load: str = "compression",
    device: str = "cpu",
    solver: str | None = None,
    tol: float = 1e-8,
    max_iter: int = 20000,
    drop_islands: bool = False,
    progress: Callable[[str], None] | None = None,
) -> Compression:
    """Uniaxial test of ``model`` between frictionless platens (see the module docstring).

    Parameters
    ----------
    model : VoxelModel
    material : Material
    axis : {'x', 'y', 'z'}
    strain : float
        Nominal strain magnitude, in ``(0, 0.05]``.
    load : {'compression', 'tension'}
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    solver : {'mg-cg', 'jacobi-cg', 'amg-cg', 'scipy-cg', 'warp-cg'}, optional
        ``mg-cg`` (default, :func:`default_solver`) and ``jacobi-cg`` are matrix-free
        (:mod:`scaffold.mechanics.voxel_fe`); the others solve the assembled ``warp.fem`` matrix
        (the reference).
    tol : float
        Relative residual of the CG solve.
    max_iter : int
    drop_islands : bool
        Remove solid pieces not connected to the load path instead of refusing the design.
    progress : callable(str), optional
        Called with each stage's name.

    Returns
    -------
    Compression
    """
    a = _axis(axis)
    if load not in LOADS:
        raise ValueError(f"unknown load {load!r}; valid: {', '.join(LOADS)}")
    strain = float(strain)
    if not math.isfinite(strain) or not (0.0 < strain <= MAX_STRAIN):
        raise ValueError(
            f"strain {strain!r} must be a small positive number, at most {MAX_STRAIN} "
            "(linear elasticity; 0.01 is a 1% strain)"
        )
    tol = _check_tol(tol)
    solver = solver or default_solver(device)
    if solver not in compression_solvers():
        raise ValueError(f"unknown solver {solver!r}; valid: {', '.join(compression_solvers())}")

    def stage(name):
        if progress is not None:
            progress(name)

    stage("load path")
    solid = check_load_path(model, axis, drop_islands=drop_islands)
    if solid is not model.solid:
        model = VoxelModel(
            solid=solid,
            voxel=model.voxel,
            origin=model.origin,
            envelope=np.ones_like(model.solid) if model.envelope is None else model.envelope,
            stiffness=model.stiffness,
            name=model.name,
        )
    thin = thin_fraction(model.solid)
    if thin > THIN_WARN_FRACTION:
        import warnings

        warnings.warn(
            f"{100 * thin:.0f}% of the solid is under 2 voxels across: the stiffness is not "
            "resolved (use a finer --voxel)",
            stacklevel=2,
        )
    if solver in ASSEMBLED_SOLVERS:
        stage("assemble")
        system = _assemble(model, material, device)
        mesh, dev = system.mesh, system.device
    else:
        from scaffold.mechanics.voxel_fe import check_memory as check_grid_memory
        from scaffold.runtime.device import resolve_device

        dev = resolve_device(device)
        check_grid_memory(model.shape, model.voxel, dev)
        stage("mesh")
        t = time.perf_counter()
        mesh = hex_mesh(model)
        timings = {"mesh": time.perf_counter() - t}
    pos = mesh.positions
    n = len(pos)
    lo = model.origin[a]
    length = model.size_mm[a]
    delta = LOADS[load] * strain * length
    bottom, top, pin, far, c = _platen_nodes(pos, a, lo, length, model.voxel)
    lateral = [k for k in range(3) if k != a]
    # start from the homogeneous solution of a solid bar: axial strain and Poisson contraction
    guess = np.zeros((n, 3))
    guess[:, a] = delta * (pos[:, a] - lo) / length
    for k in lateral:
        guess[:, k] = -material.poisson_ratio * delta / length * (pos[:, k] - pos[pin, k])
    if solver in ASSEMBLED_SOLVERS:
        x_host, f_host, vm, iterations, residual, timings = _compress_assembled(
            system, solver, a, c, bottom, top, pin, far, delta, guess, tol, max_iter, stage
        )
        levels = 0
    else:
        x_host, f_host, vm, iterations, residual, more, levels = _compress_matrix_free(
            model, mesh, material, solver, a, c, bottom, top, pin, far, delta, guess, tol,
            max_iter, dev, stage,
        )  # fmt: skip
        timings.update(more)
    force_top = float(f_host[top, a].sum())
    section = model.envelope_volume_mm3 / length
    reaction = abs(force_top)
    return Compression(
        axis=str(axis).lower(),
        load=load,
        strain=strain,
        youngs_modulus_mpa=reaction / (section * strain),
        reaction_force_n=reaction,
        relative_density=model.relative_density,
        section_area_mm2=section,
        length_mm=length,
        strain_energy_mj=0.5 * float(np.sum(x_host * f_host)),
        von_mises_mpa=vm,
        displacement_mm=x_host,
        mesh=mesh,
        shape=model.shape,
        iterations=iterations,
        residual=residual,
        solver=solver,
        device=dev,
        timings_s=timings,
        multigrid_levels=levels,
    )


def _platen_nodes(pos, a, lo, length, voxel):
    """Nodes on the platens and the two lateral pins: (bottom, top, pin, far, component)."""
    bottom = np.isclose(pos[:, a], lo, rtol=0, atol=1e-6 * voxel)
    top = np.isclose(pos[:, a], lo + length, rtol=0, atol=1e-6 * voxel)
    lateral = [k for k in range(3) if k != a]
    ib = np.nonzero(bottom)[0]
    centre = pos[ib].mean(axis=0)
    pin = ib[np.argmin(np.linalg.norm(pos[ib] - centre, axis=1))]
    far = ib[np.argmax(np.linalg.norm(pos[ib] - pos[pin], axis=1))]
    d = pos[far] - pos[pin]
    # the second pin stops the rotation about the axis: fix its component across pin -> far
    c = lateral[0] if abs(d[lateral[0]]) < abs(d[lateral[1]]) else lateral[1]
    return bottom, top, pin, far, c


def _compress_assembled(
    system, solver, a, c, bottom, top, pin, far, delta, guess, tol, max_iter, stage
):
    """The assembled path of :func:`compress`: project the platens into K, solve, recover."""
    import warp.fem as fem
    import warp.sparse as sp

    from scaffold.runtime.device import warp

    wp = warp()
    dev = system.device
    pos = system.mesh.positions
    n = len(pos)
    t = time.perf_counter()
    proj = np.zeros((n, 3, 3))
    fixed = np.zeros((n, 3))
    proj[bottom, a, a] = 1.0
    proj[top, a, a] = 1.0
    fixed[top, a] = delta
    lateral = [k for k in range(3) if k != a]
    proj[pin, lateral, lateral] = 1.0
    proj[far, c, c] = 1.0
    P = sp.bsr_diag(wp.array(proj, dtype=wp.mat33d, device=dev))
    fixed_w = wp.array(fixed, dtype=wp.vec3d, device=dev)
    A = sp.bsr_copy(system.K)
    rhs = wp.zeros(n, dtype=wp.vec3d, device=dev)
    fem.project_linear_system(A, rhs, P, fixed_w, normalize_projector=False)
    x = wp.array(guess, dtype=wp.vec3d, device=dev)
    stage("solve")
    iterations, residual = _run_solver(solver, A, rhs, x, tol=tol, max_iter=max_iter, positions=pos)
    wp.synchronize_device(dev)
    system.timings["solve"] = time.perf_counter() - t

    stage("stress")
    t = time.perf_counter()
    f = wp.zeros_like(x)
    sp.bsr_mv(system.K, x, f, alpha=1.0, beta=0.0)
    f_host = f.numpy()
    x_host = x.numpy()
    vm = _cell_von_mises(system, x)
    system.timings["stress"] = time.perf_counter() - t
    return x_host, f_host, vm, iterations, residual, dict(system.timings)


def _compress_matrix_free(
    model, mesh, material, solver, a, c, bottom, top, pin, far, delta, guess, tol, max_iter,
    device, stage,
):  # fmt: skip
    """The matrix-free path of :func:`compress`: platens as bit masks on the voxel grid's nodes
    (:func:`scaffold.mechanics.voxel_fe.solve`), results back on the mesh's nodes."""
    from scaffold.mechanics import voxel_fe

    nz, ny, nx = model.shape
    g = mesh.grid_index
    flat = (g[:, 2] * (ny + 1) + g[:, 1]) * (nx + 1) + g[:, 0]
    nodes = voxel_fe.node_count(model.shape)
    bits = np.zeros(len(flat), dtype=np.uint8)
    bits[bottom] |= np.uint8(1 << a)
    bits[top] |= np.uint8(1 << a)
    for k in range(3):
        if k != a:
            bits[pin] |= np.uint8(1 << k)
    bits[far] |= np.uint8(1 << c)
    fixed = np.zeros(nodes, dtype=np.uint8)
    fixed[flat] = bits
    prescribed = np.zeros((nodes, 3))
    prescribed[flat[top], a] = delta
    start = np.zeros((nodes, 3))
    start[flat] = guess
    scale = model.solid.astype(np.float64)
    if model.stiffness is not None:
        scale *= model.stiffness
    stage("solve")
    sol = voxel_fe.solve(
        scale,
        model.voxel,
        material.lame_mpa,
        fixed,
        prescribed,
        start,
        solver=solver,
        tol=tol,
        max_iter=max_iter,
        device=device,
    )
    del prescribed, start
    if not np.isfinite(sol.residual) or sol.residual > 100 * tol:
        raise ValueError(
            f"the {solver} solver did not converge in {sol.iterations} iterations (relative "
            f"residual {sol.residual:.1e}, wanted {tol:.0e}); the design may hang together by a "
            "thread: try a finer --voxel or a larger --max-iter"
        )
    stage("stress")
    t = time.perf_counter()
    x_host = sol.displacement.numpy()[flat]
    f_host = sol.force.numpy()[flat]
    vm = voxel_fe.von_mises_at(sol, mesh.cells, material.lame_mpa)
    timings = dict(sol.timings_s)
    timings["stress"] = time.perf_counter() - t
    levels = sol.levels if solver == "mg-cg" else 0
    return x_host, f_host, vm, sol.iterations, sol.residual, timings, levels


def _check_tol(tol) -> float:
    tol = float(tol)
    if not math.isfinite(tol) or not (1e-14 <= tol < 1e-2):
        raise ValueError(f"solver tolerance {tol!r} must be in [1e-14, 1e-2)")
    return tol


# ---------------------------------------------------------------- periodic homogenisation


@dataclass(frozen=True, eq=False)
class Homogenized:
    """Result of :func:`homogenize`.

    Attributes
    ----------
    stiffness_mpa : (6, 6) float64 [MPa]
        Homogenised stiffness in Voigt order :data:`VOIGT` (engineering shear strains).
    relative_density : float
    iterations : int
        CG iterations of the six solves together.
    solver, device : str
    timings_s : dict
    grids : int
        Shifted voxel grids averaged (:func:`homogenize_lattice`); 1 for one model.
    modulus_spread : float
        Relative standard deviation of the mean axial modulus between those grids (0 for one).
    """

    stiffness_mpa: np.ndarray
    relative_density: float
    iterations: int
    solver: str
    device: str
    timings_s: dict = field(default_factory=dict)
    grids: int = 1
    modulus_spread: float = 0.0

    @property
    def compliance_per_mpa(self) -> np.ndarray:
        """(6, 6) inverse of the stiffness, 1/MPa."""
        return np.linalg.inv(self.stiffness_mpa)

    def engineering_constants(self) -> dict:
        """Orthotropic constants: ``E_x, E_y, E_z, G_yz, G_xz, G_xy`` [MPa] and ``nu_ij``."""
        s = self.compliance_per_mpa
        out = {f"E_{ax}_mpa": 1.0 / s[i, i] for i, ax in enumerate("xyz")}
        out.update({f"G_{VOIGT[i]}_mpa": 1.0 / s[i, i] for i in (3, 4, 5)})
        for i, j in ((0, 1), (0, 2), (1, 2), (1, 0), (2, 0), (2, 1)):
            out[f"nu_{'xyz'[i]}{'xyz'[j]}"] = -s[j, i] / s[i, i]
        return {k: float(v) for k, v in out.items()}


def periodic_pieces(solid: np.ndarray) -> int:
    """Number of solid pieces of a periodic cell (face-connected, also across opposite faces)."""
    from scaffold.mechanics.model import periodic_labels

    return int(periodic_labels(solid).max())


def percolation(solid: np.ndarray) -> tuple[bool, bool, bool]:
    """Whether the periodic cell's solid connects to its own copy one cell along x, y, z.

    Checked on a 3 x 3 x 3 tiling: a voxel of the centre copy and its image in the next copy
    along an axis must lie in the same face-connected piece.
    """
    from scipy import ndimage

    labels, _ = ndimage.label(np.tile(solid, (3, 3, 3)))
    nz, ny, nx = solid.shape
    centre = labels[nz : 2 * nz, ny : 2 * ny, nx : 2 * nx]
    out = []
    for shifted in (
        labels[nz : 2 * nz, ny : 2 * ny, 2 * nx :],  # +x
        labels[nz : 2 * nz, 2 * ny :, nx : 2 * nx],  # +y
        labels[2 * nz :, ny : 2 * ny, nx : 2 * nx],  # +z
    ):
        out.append(bool(((centre == shifted) & (centre > 0)).any()))
    return tuple(out)


def homogenize(
    model: VoxelModel,
    material: Material,
    *,
    device: str = "cpu",
    solver: str | None = None,
    tol: float = 1e-8,
    max_iter: int = 20000,
) -> Homogenized:
    """Homogenised stiffness of a periodic unit cell (periodic boundary conditions).

    Parameters
    ----------
    model : VoxelModel
        One unit cell; the volume is taken to repeat along x, y and z.
    material : Material
    device, solver, tol, max_iter
        As for :func:`compress`.

    Returns
    -------
    Homogenized
    """
    import warp.sparse as sp

    from scaffold.runtime.device import warp

    wp = warp()
    tol = _check_tol(tol)
    pieces = periodic_pieces(model.solid)
    if pieces > 1:
        raise ValueError(
            f"the unit cell's solid is {pieces} separate pieces even across its periodic faces; "
            "loose pieces make the stiffness matrix singular (thin walls fall apart into voxel "
            "pieces when the voxel is coarse: use more voxels per cell)"
        )
    missing = [ax for ax, ok in zip("xyz", percolation(model.solid), strict=True) if not ok]
    if missing:
        raise ValueError(
            f"the unit cell's solid does not connect to its neighbour cell along "
            f"{', '.join(missing)}: a periodic lattice of it would fall apart (or slide) there, "
            "so it has no homogenised stiffness"
        )
    if solver is not None and solver not in ASSEMBLED_SOLVERS:
        raise ValueError(
            f"periodic homogenisation solves the assembled matrix; solver {solver!r} is not "
            f"one of {', '.join(ASSEMBLED_SOLVERS)}"
        )
    system = _assemble(model, material, device)
    dev = system.device
    # Periodic systems are singular up to a rigid translation; on an H200 Warp's CG stopped at
    # iteration 0 on them (relative residual 1), so they are solved on the host by default.
    solver = solver or "amg-cg"
    t = time.perf_counter()
    nz, ny, nx = model.shape
    g = system.mesh.grid_index
    wrapped = ((g[:, 2] % nz) * ny + (g[:, 1] % ny)) * nx + (g[:, 0] % nx)
    _, first, reduced = np.unique(wrapped, return_index=True, return_inverse=True)
    reduced_positions = system.mesh.positions[first]
    n_full, n_red = len(wrapped), int(reduced.max()) + 1
    T = sp.bsr_from_triplets(
        n_full,
        n_red,
        wp.array(np.arange(n_full, dtype=np.int32), dtype=int, device=dev),
        wp.array(reduced.astype(np.int32), dtype=int, device=dev),
        wp.array(np.broadcast_to(np.eye(3), (n_full, 3, 3)).copy(), dtype=wp.mat33d, device=dev),
    )
    Tt = sp.bsr_transposed(T)
    A = sp.bsr_mm(Tt, sp.bsr_mm(system.K, T))
    pin = np.zeros((n_red, 3, 3))
    pin[0] = np.eye(3)
    P = sp.bsr_diag(wp.array(pin, dtype=wp.mat33d, device=dev))
    rhs = wp.zeros(n_red, dtype=wp.vec3d, device=dev)
    import warp.fem as fem

    fem.project_system_matrix(A, P)
    x_pos = system.mesh.positions - np.asarray(model.origin)
    displacements = []
    iterations = 0
    force = wp.zeros(n_full, dtype=wp.vec3d, device=dev)
    for i in range(6):
        eps = np.zeros((3, 3))
        if i < 3:
            eps[i, i] = 1.0
        else:
            j, k = {3: (1, 2), 4: (0, 2), 5: (0, 1)}[i]
            eps[j, k] = eps[k, j] = 0.5
        u = wp.array(x_pos @ eps.T, dtype=wp.vec3d, device=dev)
        sp.bsr_mv(system.K, u, force, alpha=1.0, beta=0.0)
        sp.bsr_mv(Tt, force, rhs, alpha=-1.0, beta=0.0)
        sp.bsr_mv(P, rhs, rhs, alpha=-1.0, beta=1.0)  # no load on the pinned node
        fluct = wp.zeros(n_red, dtype=wp.vec3d, device=dev)
        it, _ = _run_solver(
            solver, A, rhs, fluct, tol=tol, max_iter=max_iter, positions=reduced_positions
        )
        iterations += it
        sp.bsr_mv(T, fluct, u, alpha=1.0, beta=1.0)
        displacements.append(u)
    volume = float(np.prod(model.size_mm))
    C = np.zeros((6, 6))
    hosts = [u.numpy() for u in displacements]
    for i, u in enumerate(displacements):
        sp.bsr_mv(system.K, u, force, alpha=1.0, beta=0.0)
        f = force.numpy()
        for j in range(6):
            C[j, i] = float(np.sum(hosts[j] * f)) / volume
    C = 0.5 * (C + C.T)
    wp.synchronize_device(dev)
    system.timings["solve"] = time.perf_counter() - t
    return Homogenized(
        stiffness_mpa=C,
        relative_density=model.relative_density,
        iterations=iterations,
        solver=solver,
        device=dev,
        timings_s=dict(system.timings),
    )


_R3 = 1.2207440846057596
"""Root of x^4 = x + 1: its powers give the low-discrepancy R3 sequence of grid shifts."""


def grid_shifts(count: int) -> list[tuple[float, float, float]]:
    """Offsets of ``count`` voxel grids against a lattice, in voxels along ``x, y, z``.

    One grid is the plain grid, ``(0, 0, 0)``: voxel centres at half-voxel positions, which for
    a cubic TPMS are special (its symmetry elements sit on them). More grids are the first
    ``count`` points of the R3 low-discrepancy sequence, the fractional parts of
    ``k * (1/g, 1/g^2, 1/g^3)`` for ``k = 1 .. count`` (``g`` the real root of ``x^4 = x + 1``),
    which cover the voxel evenly for any count.
    """
    if int(count) != count or count < 1:
        raise ValueError(f"the number of voxel grids must be a whole number >= 1, got {count!r}")
    if count == 1:
        return [(0.0, 0.0, 0.0)]
    alpha = np.array([_R3**-1, _R3**-2, _R3**-3])
    return [tuple(float(v) for v in np.mod(k * alpha, 1.0)) for k in range(1, int(count) + 1)]


def homogenize_lattice(
    lattice,
    material: Material,
    *,
    voxels_per_cell: int = 16,
    grids: int = 1,
    device: str = "cpu",
    solver: str | None = None,
    tol: float = 1e-8,
) -> Homogenized:
    """Homogenised stiffness of a uniform lattice's unit cell, averaged over shifted voxel grids.

    A voxel staircase of a TPMS changes with where the grid falls on the surface: on one grid
    the modulus of a gyroid-network cell scatters by about +-8 % between 8 and 32 voxels per cell,
    while the mean over 8 shifted grids stays within about +-1 % from 12 to 32 voxels per cell
    (``bench/RESULTS.md``). Each grid is matched to the target porosity and homogenised; the
    stiffness matrices are averaged.

    Parameters
    ----------
    lattice : scaffold.design.specs.Lattice
        A uniform lattice whose cell is a whole number of voxels on every axis.
    material : Material
    voxels_per_cell : int
    grids : int
        Number of shifted grids (:func:`grid_shifts`); 1 is the plain grid.
    device, solver, tol
        As for :func:`homogenize`.

    Returns
    -------
    Homogenized
        ``stiffness_mpa`` and ``relative_density`` are the means over the grids, ``iterations``
        the sum, with ``grids`` and ``modulus_spread`` set.
    """
    from scaffold.mechanics.model import voxelize_unit_cell

    runs = []
    for shift in grid_shifts(grids):
        model = voxelize_unit_cell(
            lattice, voxels_per_cell=voxels_per_cell, device=device, shift=shift
        )
        runs.append(homogenize(model, material, device=device, solver=solver, tol=tol))
    if len(runs) == 1:
        return runs[0]
    axial = np.array(
        [np.mean([r.engineering_constants()[f"E_{a}_mpa"] for a in "xyz"]) for r in runs]
    )
    return Homogenized(
        stiffness_mpa=np.mean([r.stiffness_mpa for r in runs], axis=0),
        relative_density=float(np.mean([r.relative_density for r in runs])),
        iterations=sum(r.iterations for r in runs),
        solver=runs[0].solver,
        device=runs[0].device,
        timings_s={k: sum(r.timings_s.get(k, 0.0) for r in runs) for k in runs[0].timings_s},
        grids=len(runs),
        modulus_spread=float(axial.std() / axial.mean()),
    )
