"""Matrix-free voxel finite elements: the stiffness operator, multigrid and conjugate gradients.

All solid voxels of a model share one trilinear hexahedron's stiffness (24 x 24, exact with
2 x 2 x 2 Gauss points on a cube), scaled voxel by voxel; ``y = K x`` is one gather over the
nodes (:func:`kernels.voxel_fe.stiffness_apply_kernel`) and no matrix is stored, so memory is a
few vectors of the node grid (:data:`BYTES_PER_NODE`). The same element, the same nodes and the
same boundary conditions as the assembled ``warp.fem`` system
(:mod:`scaffold.mechanics.elasticity`): the two solve the same equations.

Dirichlet conditions act through per-node bit masks: the unknown is the displacement at the free
components, the prescribed values are lifted into the right-hand side, and every vector of the
solve is zero at fixed and inactive components (the kernels keep it so).

Preconditioners (:data:`SOLVERS`):

* ``mg-cg`` -- geometric multigrid, one V-cycle per CG iteration. Each coarser level has half the
  voxels along each axis; a coarse voxel's stiffness is the mean of its 8 children's
  (rediscretised, which equals the Galerkin operator wherever the children are all solid or all
  void), and the transfer is trilinear interpolation and its transpose. Smoothing is Chebyshev
  on the block-Jacobi (3 x 3 per node) scaled operator, its interval from a power iteration;
  the coarsest level (at most :data:`COARSEST_NODES` nodes) is solved exactly (Cholesky).
* ``jacobi-cg`` -- block-Jacobi; the simple fallback (iterations grow with the grid).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

SOLVERS = ("mg-cg", "jacobi-cg")
"""Matrix-free solvers: multigrid- or block-Jacobi-preconditioned conjugate gradients."""
BYTES_PER_NODE = 520
"""Peak memory per node of the voxel grid, for the memory check: the solver's vectors, masks,
inverse diagonal blocks and coarse levels, and the host copies around them. Measured: 4.16 GB
peak RSS for the 8.1 M grid nodes of a 200^3-voxel part (``bench/RESULTS.md``, issue 17)."""
CHEBYSHEV_DEGREE = 2
"""Smoothing steps before and after the coarse correction on every level."""
CHEBYSHEV_LOWER = 0.1
"""The Chebyshev interval is ``[CHEBYSHEV_LOWER, 1.1] * lambda_max`` of ``D^-1 K``."""
COARSEST_NODES = 600
"""Coarsening stops when a level has at most this many active nodes (solved exactly there)."""
DENSE_LIMIT = 3000
"""The coarsest level is factorised only up to this many active nodes (a thin model whose grid
cannot be halved further is smoothed there instead)."""

_GAUSS = np.array([0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0)])


def corner_offsets() -> np.ndarray:
    """(8, 3) int: corner ``b`` of a voxel at ``(b & 1, (b >> 1) & 1, (b >> 2) & 1)`` (x, y, z)."""
    b = np.arange(8)
    return np.stack([b & 1, (b >> 1) & 1, (b >> 2) & 1], axis=1)


def element_stiffness(voxel: float, lame: tuple[float, float]) -> np.ndarray:
    """Stiffness of one cubic trilinear element, (24, 24) float64 [N/mm].

    Degrees of freedom ``3 * b + c``: corner ``b`` (:func:`corner_offsets`), component ``c``
    (x, y, z). Integrated with 2 x 2 x 2 Gauss points, exact for a cube.

    Parameters
    ----------
    voxel : float [mm]
        Edge of the cube.
    lame : (lambda, mu) float [MPa]
    """
    lam, mu = (float(v) for v in lame)
    corners = corner_offsets()
    d = np.zeros((6, 6))
    d[:3, :3] = lam
    d[range(3), range(3)] = lam + 2 * mu
    d[range(3, 6), range(3, 6)] = mu
    ke = np.zeros((24, 24))
    for gz in _GAUSS:
        for gy in _GAUSS:
            for gx in _GAUSS:
                p = np.array([gx, gy, gz])
                # dN_b / dx_i on the unit cube, then scaled to the voxel
                phi = np.where(corners == 1, p, 1.0 - p)
                dphi = np.where(corners == 1, 1.0, -1.0)
                grad = np.empty((8, 3))
                for i in range(3):
                    others = [a for a in range(3) if a != i]
                    grad[:, i] = dphi[:, i] * phi[:, others[0]] * phi[:, others[1]] / voxel
                b = np.zeros((6, 24))
                for n in range(8):
                    gx_, gy_, gz_ = grad[n]
                    c = 3 * n
                    b[0, c], b[1, c + 1], b[2, c + 2] = gx_, gy_, gz_
                    b[3, c + 1], b[3, c + 2] = gz_, gy_  # yz
                    b[4, c], b[4, c + 2] = gz_, gx_  # xz
                    b[5, c], b[5, c + 1] = gy_, gx_  # xy
                ke += b.T @ d @ b * (voxel**3 / 8.0)
    return 0.5 * (ke + ke.T)


def _blocks(ke: np.ndarray) -> np.ndarray:
    """(24, 24) -> (8, 8, 3, 3) corner blocks."""
    return ke.reshape(8, 3, 8, 3).transpose(0, 2, 1, 3).copy()


def uniform_stencil(blocks: np.ndarray) -> np.ndarray:
    """(27, 3, 3): a node's couplings to its 27 neighbours inside a uniform region.

    Neighbour ``m = 9 (dz + 1) + 3 (dy + 1) + (dx + 1)``; the sum over the 8 voxels around the
    node of their ``(8, 8, 3, 3)`` element ``blocks``.
    """
    off = corner_offsets()
    out = np.zeros((27, 3, 3))
    for e in range(8):
        a = 7 - e  # the node's corner in voxel e (voxel origin = node - 1 + offset e)
        for b in range(8):
            dx, dy, dz = off[e] - 1 + off[b]
            out[9 * (dz + 1) + 3 * (dy + 1) + (dx + 1)] += blocks[a, b]
    return out


def node_count(shape) -> int:
    """Nodes of the grid of a ``(nz, ny, nx)`` voxel volume."""
    nz, ny, nx = shape
    return (nz + 1) * (ny + 1) * (nx + 1)


def check_memory(shape, voxel: float, device: str, *, limit_bytes: int | None = None) -> None:
    """Refuse a model whose matrix-free solve would not fit, saying what would.

    Raises
    ------
    ValueError
        With the estimated need, what is available and a voxel size that would fit.
    """
    from scaffold.runtime.device import available_memory_bytes, warp

    nodes = node_count(shape)
    need = nodes * BYTES_PER_NODE
    if limit_bytes is not None:
        have = int(limit_bytes)
    elif str(device).startswith("cuda"):
        have = int(getattr(warp().get_device(device), "free_memory", available_memory_bytes()))
    else:
        have = available_memory_bytes()
    if need > have:
        fit = voxel * (need / have) ** (1.0 / 3.0)
        raise ValueError(
            f"a voxel model of {nodes:,} grid nodes needs about {need / 1e9:.1f} GB for the "
            f"matrix-free solve, only {have / 1e9:.1f} GB is free on {device}: use --voxel "
            f"{fit:.3g} or coarser"
        )


def _launch_rows(kernel, shape_nodes, head, outputs, device):
    """A node-grid kernel ``(*head, z0, zw, *outputs)``, split into z slabs on the CPU."""
    from scaffold.fields.solid import launch_z

    launch_z(kernel, shape_nodes, head, [], outputs, device)


# ---------------------------------------------------------------- one level


@dataclass(eq=False)
class VoxelLevel:
    """The masked stiffness operator of one voxel grid on one device (no stored matrix).

    Attributes
    ----------
    shape : (nz, ny, nx) int
        Voxel counts.
    voxel : float [mm]
    scale : wp.array3d float64
        Stiffness multiplier per voxel, 0 in void.
    ke : wp.array2d mat33d
        (8, 8) blocks of the element stiffness of a voxel of this level.
    stencil : wp.array mat33d
        (27,) couplings of a node inside a uniform region (:func:`uniform_stencil`).
    fixed, free : wp.array uint8
        Per node: bits of the components held by a boundary condition; bits of the free ones
        (active, not fixed).
    dinv : wp.array mat33d
        Inverse 3 x 3 diagonal block per node (0 at fixed components).
    lambda_max : float
        Largest eigenvalue estimate of ``D^-1 K`` (Chebyshev smoothing).
    """

    shape: tuple
    voxel: float
    scale: object
    ke: object
    stencil: object
    fixed: object
    free: object
    dinv: object = None
    lambda_max: float = 0.0
    work: dict = field(default_factory=dict)

    @property
    def device(self) -> str:
        return str(self.scale.device)

    @property
    def nodes(self) -> int:
        return node_count(self.shape)

    @property
    def node_shape(self) -> tuple:
        nz, ny, nx = self.shape
        return (nz + 1, ny + 1, nx + 1)

    def vector(self, name: str):
        """A work vector of this level kept under ``name`` (zeros when first made)."""
        from scaffold.runtime.device import warp

        wp = warp()
        v = self.work.get(name)
        if v is None:
            v = wp.zeros(self.nodes, dtype=wp.vec3d, device=self.device)
            self.work[name] = v
        return v

    def apply(self, u, y, *, masked: bool = True) -> None:
        """``y = K u``; ``masked``: only at free components (``u`` must be 0 at the others)."""
        from kernels.voxel_fe import stiffness_apply_kernel

        _launch_rows(
            stiffness_apply_kernel,
            self.node_shape,
            [u, self.scale, self.ke, self.stencil, self.free, int(masked)],
            [y],
            self.device,
        )

    def prepare_smoother(self, *, power_steps: int = 12, seed: int = 0) -> None:
        """Inverse diagonal blocks and the power-iteration estimate of ``lambda_max(D^-1 K)``."""
        from kernels.voxel_fe import block_diagonal_inverse_kernel, block_jacobi_kernel
        from scaffold.runtime.device import warp

        wp = warp()
        dev = self.device
        self.dinv = wp.zeros(self.nodes, dtype=wp.mat33d, device=dev)
        wp.launch(
            block_diagonal_inverse_kernel,
            dim=self.node_shape,
            inputs=[self.scale, self.ke, self.free],
            outputs=[self.dinv],
            device=dev,
        )
        free = _free_components(self.free.numpy())
        rng = np.random.default_rng(seed)
        v = wp.array(rng.standard_normal((self.nodes, 3)) * free, dtype=wp.vec3d, device=dev)
        q = wp.zeros_like(v)
        lam = 0.0
        for _ in range(power_steps):
            norm = math.sqrt(dot(v, v))
            if norm == 0.0:
                break
            _scale_vector(v, 1.0 / norm)
            self.apply(v, q)
            wp.launch(
                block_jacobi_kernel,
                dim=self.nodes,
                inputs=[self.dinv, q],
                outputs=[v],
                device=v.device,
            )
            lam = math.sqrt(dot(v, v))
        self.lambda_max = 1.1 * lam if lam > 0 else 1.0

    def jacobi(self, r, z) -> None:
        """``z = D^-1 r``."""
        from kernels.voxel_fe import block_jacobi_kernel
        from scaffold.runtime.device import warp

        warp().launch(
            block_jacobi_kernel, dim=self.nodes, inputs=[self.dinv, r], outputs=[z], device=z.device
        )

    def smooth(self, b, x, *, degree: int, zero_start: bool, q=None) -> None:
        """``degree`` Chebyshev steps on ``K x = b`` (``x`` 0 on entry when ``zero_start``)."""
        from kernels.voxel_fe import axpby_kernel, chebyshev_step_kernel
        from scaffold.runtime.device import warp

        wp = warp()
        r, d = self.vector("smooth_r"), self.vector("smooth_d")
        q = q if q is not None else self.vector("q")
        if zero_start:
            wp.copy(r, b)
        else:
            self.apply(x, q)
            wp.launch(
                axpby_kernel, dim=self.nodes, inputs=[1.0, b, -1.0, q], outputs=[r], device=r.device
            )
        upper = self.lambda_max
        lower = CHEBYSHEV_LOWER * upper
        theta, delta = 0.5 * (upper + lower), 0.5 * (upper - lower)
        sigma = theta / delta
        rho = 1.0 / sigma
        wp.launch(
            chebyshev_step_kernel,
            dim=self.nodes,
            inputs=[self.dinv, r, 0.0, 1.0 / theta],
            outputs=[d, x],
            device=d.device,
        )
        for _ in range(degree - 1):
            self.apply(d, q)
            wp.launch(
                axpby_kernel, dim=self.nodes, inputs=[-1.0, q, 1.0, r], outputs=[r], device=r.device
            )
            rho_new = 1.0 / (2.0 * sigma - rho)
            wp.launch(
                chebyshev_step_kernel,
                dim=self.nodes,
                inputs=[self.dinv, r, rho_new * rho, 2.0 * rho_new / delta],
                outputs=[d, x],
                device=d.device,
            )
            rho = rho_new


def _free_components(bits: np.ndarray) -> np.ndarray:
    """(N,) uint8 bits -> (N, 3) float 0/1."""
    return np.stack([(bits >> c) & 1 for c in range(3)], axis=1).astype(np.float64)


def _scale_vector(v, factor: float) -> None:
    from kernels.voxel_fe import axpby_kernel
    from scaffold.runtime.device import warp

    warp().launch(
        axpby_kernel,
        dim=v.shape[0],
        inputs=[float(factor), v, 0.0, v],
        outputs=[v],
        device=v.device,
    )


def dot(a, b) -> float:
    """``a . b`` of two node vectors (partial sums on the device, the rest on the host)."""
    from kernels.voxel_fe import dot_partial_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    dev = a.device
    parts = 4096 if dev.is_cuda else 1
    out = wp.empty(parts, dtype=wp.float64, device=dev)
    wp.launch(dot_partial_kernel, dim=parts, inputs=[a, b, a.shape[0]], outputs=[out], device=dev)
    return float(out.numpy().sum())


def make_level(scale, voxel: float, lame, fixed) -> VoxelLevel:
    """A level from a voxel ``scale`` (wp.array3d float64) and per-node ``fixed`` bits."""
    from kernels.voxel_fe import active_nodes_kernel, free_bits_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    dev = scale.device
    shape = tuple(scale.shape)
    blocks = _blocks(element_stiffness(voxel, lame))
    ke = wp.array(blocks, dtype=wp.mat33d, device=dev)
    stencil = wp.array(uniform_stencil(blocks), dtype=wp.mat33d, device=dev)
    n = node_count(shape)
    active = wp.zeros(n, dtype=wp.uint8, device=dev)
    nz, ny, nx = shape
    wp.launch(
        active_nodes_kernel,
        dim=(nz + 1, ny + 1, nx + 1),
        inputs=[scale],
        outputs=[active],
        device=active.device,
    )
    free = wp.zeros(n, dtype=wp.uint8, device=dev)
    wp.launch(free_bits_kernel, dim=n, inputs=[active, fixed], outputs=[free], device=free.device)
    return VoxelLevel(
        shape=shape, voxel=float(voxel), scale=scale, ke=ke, stencil=stencil, fixed=fixed, free=free
    )


def coarser_level(level: VoxelLevel, lame) -> VoxelLevel:
    """The next level: half the voxels per axis (rounded up), stiffness the children's mean."""
    from kernels.voxel_fe import coarsen_bits_kernel, coarsen_scale_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    dev = level.device
    nz, ny, nx = level.shape
    cshape = tuple((s + 1) // 2 for s in level.shape)
    cz, cy, cx = cshape
    scale = wp.zeros(cshape, dtype=wp.float64, device=dev)
    wp.launch(
        coarsen_scale_kernel, dim=cshape, inputs=[level.scale], outputs=[scale], device=scale.device
    )
    fixed = wp.zeros(node_count(cshape), dtype=wp.uint8, device=dev)
    wp.launch(
        coarsen_bits_kernel,
        dim=(cz + 1, cy + 1, cx + 1),
        inputs=[level.fixed, nz, ny, nx, cy, cx],
        outputs=[fixed],
        device=fixed.device,
    )
    return make_level(scale, 2.0 * level.voxel, lame, fixed)


# ---------------------------------------------------------------- preconditioners


class BlockJacobi:
    """``z = D^-1 r`` with the 3 x 3 diagonal blocks of the fine level."""

    name = "jacobi-cg"

    def __init__(self, level: VoxelLevel):
        if level.dinv is None:
            level.prepare_smoother(power_steps=0)
        self.level = level

    def __call__(self, r, z) -> None:
        self.level.jacobi(r, z)


class Multigrid:
    """One geometric-multigrid V-cycle as a preconditioner (see the module docstring).

    Parameters
    ----------
    level : VoxelLevel
        The fine level (the operator CG solves).
    lame : (lambda, mu) float [MPa]
    degree : int, optional
        Chebyshev steps before and after each coarse correction (:data:`CHEBYSHEV_DEGREE`).
    """

    name = "mg-cg"

    def __init__(self, level: VoxelLevel, lame, *, degree: int | None = None):
        self.degree = int(CHEBYSHEV_DEGREE if degree is None else degree)
        self.levels = [level]
        while True:
            last = self.levels[-1]
            active = int(np.count_nonzero(last.free.numpy()))
            if active <= COARSEST_NODES or min(last.shape) < 2:
                break
            self.levels.append(coarser_level(last, lame))
        for lv in self.levels[:-1]:
            lv.prepare_smoother()
        self._prepare_coarsest()

    @property
    def depth(self) -> int:
        return len(self.levels)

    def _prepare_coarsest(self) -> None:
        from scipy.linalg import cho_factor, cho_solve
        from threadpoolctl import threadpool_limits

        from scaffold.runtime.device import warp

        wp = warp()
        lv = self.levels[-1]
        bits = lv.free.numpy()
        nodes = np.nonzero(bits)[0]
        self.dense = None
        if len(nodes) > DENSE_LIMIT:
            lv.prepare_smoother()
            return
        k = _dense_stiffness(lv, nodes)
        free = _free_components(bits[nodes]).ravel() > 0
        inv = np.zeros_like(k)
        sub = k[np.ix_(free, free)]
        if sub.size:
            # BLAS threads fight over a small factorisation on a few shared cores
            with threadpool_limits(limits=1, user_api="blas"):
                try:
                    part = cho_solve(cho_factor(sub), np.eye(len(sub)))
                except np.linalg.LinAlgError:  # a loose coarse piece: regularised
                    sub = sub + 1e-8 * np.diag(np.diag(sub)).max() * np.eye(len(sub))
                    part = cho_solve(cho_factor(sub), np.eye(len(sub)))
            inv[np.ix_(free, free)] = part
        self.dense = (
            wp.array(inv, dtype=wp.float64, device=lv.device),
            wp.array(nodes.astype(np.int32), dtype=int, device=lv.device),
        )

    def __call__(self, r, z) -> None:
        """``z = M^-1 r`` (one V-cycle from zero)."""
        z.zero_()
        self._cycle(0, r, z)

    def _cycle(self, i: int, b, x) -> None:
        from kernels.voxel_fe import (
            axpby_kernel,
            dense_apply_kernel,
            prolong_add_kernel,
            restrict_kernel,
        )
        from scaffold.runtime.device import warp

        wp = warp()
        lv = self.levels[i]
        if i == len(self.levels) - 1:
            if self.dense is not None:
                a, nodes = self.dense
                wp.launch(
                    dense_apply_kernel,
                    dim=nodes.shape[0],
                    inputs=[a, nodes, b],
                    outputs=[x],
                    device=x.device,
                )
            else:
                lv.smooth(b, x, degree=4 * self.degree, zero_start=True)
            return
        q = lv.vector("q")
        lv.smooth(b, x, degree=self.degree, zero_start=True, q=q)
        lv.apply(x, q)
        r = lv.vector("residual")
        wp.launch(
            axpby_kernel, dim=lv.nodes, inputs=[1.0, b, -1.0, q], outputs=[r], device=r.device
        )
        nxt = self.levels[i + 1]
        nz, ny, nx = lv.shape
        cz, cy, cx = nxt.shape
        cb, cx_ = nxt.vector("b"), nxt.vector("x")
        wp.launch(
            restrict_kernel,
            dim=(cz + 1, cy + 1, cx + 1),
            inputs=[r, nxt.free, nz, ny, nx, cy, cx],
            outputs=[cb],
            device=cb.device,
        )
        cx_.zero_()
        self._cycle(i + 1, cb, cx_)
        wp.launch(
            prolong_add_kernel,
            dim=(nz + 1, ny + 1, nx + 1),
            inputs=[cx_, lv.free, cy, cx, ny, nx],
            outputs=[x],
            device=x.device,
        )
        lv.smooth(b, x, degree=self.degree, zero_start=False, q=q)


def _dense_stiffness(level: VoxelLevel, nodes: np.ndarray) -> np.ndarray:
    """Assembled (3 m, 3 m) stiffness of ``level`` over its ``nodes`` (host, small levels)."""
    scale = level.scale.numpy()
    nz, ny, nx = level.shape
    ke = level.ke.numpy().transpose(0, 2, 1, 3).reshape(24, 24)
    compact = np.full(level.nodes, -1, dtype=np.int64)
    compact[nodes] = np.arange(len(nodes))
    vz, vy, vx = np.nonzero(scale)
    off = corner_offsets()
    ids = ((vz[:, None] + off[:, 2]) * (ny + 1) + (vy[:, None] + off[:, 1])) * (nx + 1) + (
        vx[:, None] + off[:, 0]
    )
    local = compact[ids]  # (E, 8); -1 where a corner has no free component
    dofs = (3 * local[:, :, None] + np.arange(3)).reshape(len(ids), 24)
    dofs[np.repeat(local < 0, 3, axis=1)] = -1
    k = np.zeros((3 * len(nodes), 3 * len(nodes)))
    s = scale[vz, vy, vx]
    for e in range(len(ids)):
        d = dofs[e]
        ok = d >= 0
        dd = d[ok]
        k[np.ix_(dd, dd)] += s[e] * ke[np.ix_(ok, ok)]
    return k


# ---------------------------------------------------------------- conjugate gradients


def conjugate_gradient(
    level: VoxelLevel, b, x, preconditioner, *, tol: float, max_iter: int
) -> tuple[int, float]:
    """Preconditioned CG on ``K x = b`` at the free components; ``x`` holds the start.

    Returns
    -------
    iterations : int
    residual : float
        ``||b - K x|| / ||b||`` recomputed at the end.
    """
    from kernels.voxel_fe import axpby_kernel, cg_step_kernel, xpby_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    n = level.nodes
    r, z, p, q = (level.vector(k) for k in ("cg_r", "cg_z", "cg_p", "q"))
    level.apply(x, q)
    wp.launch(axpby_kernel, dim=n, inputs=[1.0, b, -1.0, q], outputs=[r], device=r.device)
    norm_b = math.sqrt(dot(b, b))
    if norm_b == 0.0:
        x.zero_()
        return 0, 0.0
    preconditioner(r, z)
    wp.copy(p, z)
    rz = dot(r, z)
    iterations = 0
    while iterations < max_iter:
        if math.sqrt(dot(r, r)) <= tol * norm_b:
            break
        level.apply(p, q)
        pq = dot(p, q)
        if not pq > 0.0:
            break
        alpha = rz / pq
        wp.launch(cg_step_kernel, dim=n, inputs=[p, q, alpha], outputs=[x, r], device=x.device)
        iterations += 1
        preconditioner(r, z)
        rz_new = dot(r, z)
        wp.launch(xpby_kernel, dim=n, inputs=[z, rz_new / rz], outputs=[p], device=p.device)
        rz = rz_new
    level.apply(x, q)
    wp.launch(axpby_kernel, dim=n, inputs=[1.0, b, -1.0, q], outputs=[r], device=r.device)
    return iterations, math.sqrt(dot(r, r)) / norm_b


# ---------------------------------------------------------------- a solve with prescribed values


@dataclass(frozen=True, eq=False)
class VoxelSolution:
    """Displacement and nodal forces of a matrix-free solve, on the node grid.

    Attributes
    ----------
    displacement : wp.array vec3d [mm]
        Per grid node (0 at inactive nodes).
    force : wp.array vec3d [N]
        ``K u`` per grid node (the reactions at fixed components).
    level : VoxelLevel
        The fine operator.
    iterations : int
    residual : float
    solver : str
    levels : int
        Multigrid levels (1 for ``jacobi-cg``).
    timings_s : dict
    """

    displacement: object
    force: object
    level: VoxelLevel
    iterations: int
    residual: float
    solver: str
    levels: int
    timings_s: dict


def solve(
    scale: np.ndarray,
    voxel: float,
    lame,
    fixed: np.ndarray,
    prescribed: np.ndarray,
    guess: np.ndarray,
    *,
    solver: str = "mg-cg",
    tol: float = 1e-8,
    max_iter: int = 20000,
    device: str = "cpu",
) -> VoxelSolution:
    """Solve ``K u = 0`` at the free components with ``u`` prescribed at the fixed ones.

    Parameters
    ----------
    scale : (nz, ny, nx) float64
        Stiffness multiplier per voxel, 0 in void.
    voxel : float [mm]
    lame : (lambda, mu) float [MPa]
    fixed : (N,) uint8
        Fixed-component bits per grid node (``N`` = :func:`node_count`).
    prescribed : (N, 3) float64 [mm]
        Values at the fixed components (others ignored).
    guess : (N, 3) float64 [mm]
        Start at the free components.
    solver : {'mg-cg', 'jacobi-cg'}
    tol : float
    max_iter : int
    device : str

    Returns
    -------
    VoxelSolution
    """
    from kernels.voxel_fe import axpby_kernel
    from scaffold.runtime.device import warp

    if solver not in SOLVERS:
        raise ValueError(f"unknown matrix-free solver {solver!r}; valid: {', '.join(SOLVERS)}")
    wp = warp()
    timings = {}
    t = time.perf_counter()
    level = make_level(
        wp.array(np.ascontiguousarray(scale, dtype=np.float64), dtype=wp.float64, device=device),
        voxel,
        lame,
        wp.array(np.ascontiguousarray(fixed, dtype=np.uint8), dtype=wp.uint8, device=device),
    )
    n = level.nodes
    held = _free_components(np.asarray(fixed, dtype=np.uint8))
    g = wp.array(np.asarray(prescribed, dtype=np.float64) * held, dtype=wp.vec3d, device=device)
    del held
    b = wp.zeros(n, dtype=wp.vec3d, device=device)
    level.apply(g, b)
    wp.launch(axpby_kernel, dim=n, inputs=[0.0, b, -1.0, b], outputs=[b], device=b.device)
    free = _free_components(level.free.numpy())
    x = wp.array(np.asarray(guess, dtype=np.float64) * free, dtype=wp.vec3d, device=device)
    del free  # host copies: the solve needs none of them
    pre = Multigrid(level, lame) if solver == "mg-cg" else BlockJacobi(level)
    wp.synchronize_device(device)
    timings["setup"] = time.perf_counter() - t
    t = time.perf_counter()
    iterations, residual = conjugate_gradient(level, b, x, pre, tol=tol, max_iter=max_iter)
    depth = pre.depth if isinstance(pre, Multigrid) else 1
    del pre  # the coarse levels and the work vectors go before the forces come
    level.work.clear()
    wp.launch(axpby_kernel, dim=n, inputs=[1.0, g, 1.0, x], outputs=[x], device=x.device)
    force = b  # b is spent: its memory holds K u
    level.apply(x, force, masked=False)
    wp.synchronize_device(device)
    timings["solve"] = time.perf_counter() - t
    return VoxelSolution(
        displacement=x,
        force=force,
        level=level,
        iterations=iterations,
        residual=residual,
        solver=solver,
        levels=depth,
        timings_s=timings,
    )


def von_mises_at(solution: VoxelSolution, cells: np.ndarray, lame) -> np.ndarray:
    """Von Mises stress at the centres of voxels ``cells`` ((C, 3) int ``[z, y, x]``), MPa."""
    from kernels.voxel_fe import voxel_stress_kernel
    from scaffold.runtime.device import warp

    wp = warp()
    lv = solution.level
    dev = lv.device
    out = wp.zeros(len(cells), dtype=wp.float64, device=dev)
    wp.launch(
        voxel_stress_kernel,
        dim=len(cells),
        inputs=[
            solution.displacement,
            lv.scale,
            wp.array(np.asarray(cells, dtype=np.int32), dtype=wp.vec3i, device=dev),
            float(lv.voxel),
            wp.vec2d(*lame),
        ],
        outputs=[out],
    )
    return out.numpy()
