"""Solid functions of TPMS lattices on voxel grids, and their voxel porosity (Warp kernels).

The solid function is ``f = max(kind(phi(2 pi r / a), level), sdf_domain(r) * 2 pi / a_min)``:
``<= 0`` in solid, ``> 0`` in void, the domain's outside void, so the part is closed. The domain's
signed distance (mm) is scaled by ``2 pi / a_min`` so both terms have about the same gradient.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

import numpy as np

from scaffold.design.specs import Domain, Grid, Lattice
from scaffold.runtime.device import resolve_device, warp


@dataclass(frozen=True)
class VoxelPorosity:
    """Volumes measured on the grid, in voxels (node fractions, see ``porosity_counts_kernel``).

    Attributes
    ----------
    inside : float
        Domain volume.
    solid : float
        Solid volume (all inside the domain).
    """

    inside: float
    solid: float

    @property
    def porosity(self) -> float:
        """Void fraction of the domain's nodes."""
        return 1.0 - self.solid / self.inside if self.inside else float("nan")


def _vec3(v):
    return warp().vec3(*(float(x) for x in v))


_MESHES: dict = {}


def cpu_threads() -> int:
    """Threads for CPU launches: one per core (Warp runs a CPU launch on one core)."""
    return max(
        1,
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1),
    )


def z_slabs(nz: int, device, *, threads: int | None = None) -> list[tuple[int, int]]:
    """The z slabs ``[(first row, end row), ...]`` :func:`launch_z` splits ``nz`` rows into:
    one per thread on the CPU (``threads``, default one per core) when there are at least two
    rows a thread, else (and on CUDA) one."""
    n = threads or cpu_threads()
    if not str(device).startswith("cpu") or n == 1 or nz < 2 * n:
        return [(0, nz)]
    bounds = np.linspace(0, nz, n + 1).astype(int)
    return [(int(bounds[t]), int(bounds[t + 1])) for t in range(n)]


def launch_z(
    kernel,
    dim,
    head,
    tail,
    outputs,
    device,
    *,
    private: bool = False,
    threads: int | None = None,
    z0: int = 0,
    row0: int = 0,
):
    """Launch a kernel with parameters ``(*head, z0, zw, *tail, *outputs)`` over z slabs.

    ``z0`` is the grid z index of the first row covered (a brick's start); the kernel writes /
    reads rows ``zw`` of its arrays, which start at the brick: ``zw`` is ``row0`` for the
    first row covered (a brick's halo row sits below it). On the CPU the slabs run in
    parallel threads (a Warp CPU launch uses one core and releases the GIL); on CUDA it is one
    launch. ``private`` outputs (reductions) get one copy per thread, summed at the end, since
    CPU kernels do not synchronise between threads. Row indices are integers all the way, so
    every split gives bitwise the same result.
    """
    from concurrent.futures import ThreadPoolExecutor

    wp = warp()
    slabs = z_slabs(int(dim[0]), device, threads=threads)
    if len(slabs) == 1:
        wp.launch(kernel, dim=dim, inputs=[*head, z0, row0, *tail], outputs=outputs, device=device)
        return
    wp.load_module(kernel.module, device=device)
    n = len(slabs)
    parts = [[wp.zeros_like(o) for o in outputs] if private else outputs for _ in range(n)]

    def run(t):
        a, b = slabs[t]
        wp.launch(
            kernel,
            dim=(b - a, *dim[1:]),
            inputs=[*head, z0 + a, row0 + a, *tail],
            outputs=parts[t],
            device=device,
        )

    with ThreadPoolExecutor(n) as pool:
        list(pool.map(run, range(n)))
    if private:
        for k, o in enumerate(outputs):
            o.assign(sum(p[k].numpy() for p in parts))


def x_axis_table(lattice: Lattice, grid: Grid, device):
    """The x terms of ``lattice``'s surface for each grid column
    (:func:`kernels.fields.axis_table_kernel`, ``(nx,)`` vec4) where the grid kernels on
    ``device`` read them (:func:`kernels.fields.sweeps_table`: a separable surface on the
    CPU), else a one-element placeholder they do not read."""
    from kernels.fields import axis_table_kernel, sweeps_table

    wp = warp()
    if not sweeps_table(lattice.surface, str(device).startswith("cpu")):
        return wp.zeros(1, dtype=wp.vec4, device=device)
    table = wp.empty(grid.shape[2], dtype=wp.vec4, device=device)
    wp.launch(
        axis_table_kernel,
        dim=grid.shape[2],
        inputs=[_vec3(grid.origin), _vec3((grid.voxel,) * 3),
                _vec3([1.0 / a for a in lattice.cell_size])],
        outputs=[table],
        device=device,
    )  # fmt: skip
    return table


def _launch_grid(kernel_for, shape, head, tail, outputs, device, *, z0: int = 0):
    """:func:`launch_z` of a grid kernel ``kernel_for(rows)`` (:func:`kernels.fields.sweep_end`)
    over a ``shape`` grid: on the CPU with ``rows``, one thread per (z, y) row (each thread's
    sweep along x keeps the row's terms and saves a call per node), else one per node (CUDA)."""
    rows = str(device).startswith("cpu")
    dim = (*shape[:2], 1) if rows else tuple(shape)
    launch_z(kernel_for(rows), dim, head, tail, outputs, device, z0=z0)


MESH_BAND_VOXELS = 6
"""A mesh domain's distance is exact within at least this many voxels of its surface (beyond
the skin) for graded, blended and hierarchical designs and where no lattice is named; wider for
steep surfaces (:func:`mesh_band`)."""

MESH_BAND_UNIFORM_MIN = 3
"""The narrowest band (voxels) of a uniform design's mesh domain (:func:`mesh_band`)."""

_MESH_CACHE_SIZE = 4


@functools.cache
def _surface_gradient(surface: str, terms: tuple) -> float:
    """Largest |grad phi| over one unit cell (per unit of ``q = 2 pi r / a``), sampled."""
    from kernels.fields import surface_values_kernel

    wp = warp()
    n = 48
    values = wp.empty((n, n, n), dtype=float, device="cpu")
    h = 1.0 / n
    wp.launch(
        surface_values_kernel(surface),
        dim=values.shape,
        inputs=[_vec3((0.0, 0.0, 0.0)), _vec3((h, h, h)), _vec3((1.0, 1.0, 1.0)),
                terms_array(terms, "cpu")],
        outputs=[values],
        device="cpu",
    )  # fmt: skip
    v = values.numpy()
    g = np.gradient(np.pad(v, 1, mode="wrap"), 2 * math.pi * h)
    return float(np.sqrt(sum(c * c for c in g))[1:-1, 1:-1, 1:-1].max())


def mesh_band(lattice: Lattice | None, grid: Grid) -> float:
    """Voxels of a mesh domain's exact distance band for ``lattice``.

    Beyond the band the distance is clamped (``-band`` inside, ``band`` outside). With ``L =
    max|grad phi|`` (per unit of ``q = 2 pi r / a``, over the steepest axis, hierarchical pores
    and a blend's second surface included), the lattice term changes by at most ``L`` over a
    voxel in units of the domain term's change (``2 pi / a_min`` per mm). The clamp changes the
    solid function only inside, at nodes where the lattice term is below ``-band`` (deep in the
    solid); outside it stays positive. So it changes nothing a consumer reads where

    * no such node is next to a node of the other sign (marching cubes' vertices):
      ``band > L``;
    * none is in the central-difference stencil of a node whose solid fraction is between 0
      and 1 (``|f| < |grad f| h / 2 <= sqrt(3) L / 2``, the porosity counts):
      ``band >= (1 + sqrt(3) / 2) L``, and ``band >= sqrt(3) L / 2 + 1`` where the domain term
      is the one near 0;
    * the domain's own volume fraction (exact within half a voxel) and the skin (the band
      starts beyond it) are unaffected.

    A uniform design gets that bound (5 % over it for the sampled gradient, at least
    :data:`MESH_BAND_UNIFORM_MIN`); graded, blended and hierarchical ones, whose level also
    varies in space, keep twice a voxel and a half's change (``3 L``, at least
    :data:`MESH_BAND_VOXELS`).
    """
    if lattice is None:
        return float(MESH_BAND_VOXELS)
    surfaces = [lattice.surface] + ([lattice.blend.surface] if lattice.blend else [])
    g = max(_surface_gradient(s, lattice.terms if s == lattice.surface else ()) for s in surfaces)
    if lattice.fractal is not None:
        g *= 1.0 + abs(lattice.fractal.amplitude) * lattice.fractal.ratio
    a = lattice.min_cell_size
    cells = lattice.cell_size if isinstance(lattice.cell_size, tuple) else (a, a, a)
    g *= a / min(cells)  # the steepest axis, against the domain term's 2 pi / a_min
    if lattice.is_uniform:
        root = 0.5 * math.sqrt(3.0)
        need = max((1.0 + root) * g, root * g + 1.0) * 1.05
        return float(max(MESH_BAND_UNIFORM_MIN, math.ceil(need)))
    return float(max(MESH_BAND_VOXELS, math.ceil(3.0 * max(g, 1.0))))


def _domain_args(domain: Domain, device="cpu", grid: Grid | None = None, rows=None, lattice=None):
    """(size vec3, id) for a domain's kernels (:func:`_domain_name`).

    A mesh domain on a grid gets its distance volume over grid rows ``rows = (first, last)``
    (default: all), made once and cached (:func:`mesh_distance_volume`, its band for
    ``lattice``: :func:`mesh_band`; a count reuses the field's); without a grid, its Warp mesh
    (queried per node).
    """
    wp = warp()
    if domain.shape != "mesh":
        return _vec3(domain.size), wp.uint64(0)
    key = (id(domain), str(device))
    if key not in _MESHES:
        points = wp.array(domain.vertices, dtype=wp.vec3, device=device)
        indices = wp.array(domain.faces.astype(np.int32).ravel(), dtype=int, device=device)
        for old in [k for k in _MESHES if k[0] != id(domain)]:
            del _MESHES[old]  # keep only the domain in use alive
        _MESHES[key] = (domain, wp.Mesh(points=points, indices=indices))
    mesh = _MESHES[key][1]
    if grid is None:
        return _vec3(domain.size), wp.uint64(mesh.id)
    rows = (0, grid.shape[0] - 1) if rows is None else (int(rows[0]), int(rows[1]))
    band = mesh_band(lattice, grid)
    base = (id(domain), str(device), grid, rows)
    found = [k for k in _MESHES if k[:4] == base and (lattice is None or k[4] >= band)]
    if found:
        return _vec3(domain.size), wp.uint64(_MESHES[found[0]][1].ptr)
    volumes = [k for k in _MESHES if len(k) == 5]
    for old in volumes[: max(0, len(volumes) - _MESH_CACHE_SIZE + 1)]:
        del _MESHES[old]
    volume = mesh_distance_volume(mesh, domain, grid, rows, band_voxels=band)
    _MESHES[(*base, band)] = (domain, volume)
    return _vec3(domain.size), wp.uint64(volume.ptr)


def _domain_name(domain: Domain) -> str:
    """The domain function kernels are built with (:data:`kernels.domains.DOMAINS`): a mesh
    domain reads its distance volume on the grid."""
    return "mesh_grid" if domain.shape == "mesh" else domain.shape


def mesh_distance_volume(
    mesh, domain: Domain, grid: Grid, rows: tuple[int, int], *, band_voxels=MESH_BAND_VOXELS
):
    """A mesh domain's signed distance at the nodes of grid rows ``rows`` (inclusive), as the
    distance grid :func:`kernels.domains.mesh_grid` reads (its address is the domain's id).

    Exact within ``band_voxels`` voxels (plus the skin) of the surface; beyond, ``-band``
    inside and ``band`` outside, the side from the parity of the crossings of each row's ray
    (:func:`kernels.domains.row_crossings_kernel`). The exact distances are the closest of the
    few triangles each ``4^3`` block of nodes can be closest to
    (:func:`kernels.domains.block_faces_kernel`: two bounded queries per block, each face kept
    with a half-space it lies in, so a node skips the faces it is provably farther from than
    its closest so far), bitwise the per-node closest-point queries they replace at a fraction
    of their cost. Once per design
    (and rows: a brick's when tiled).

    Returns
    -------
    wp.array float32
        :data:`kernels.domains.DISTANCE_HEADER` floats of header, then ``(rows, ny, nx)``
        distances [mm].
    """
    from kernels.domains import (
        DISTANCE_HEADER,
        block_faces_kernel,
        mesh_distance_kernel,
        row_crossings_kernel,
    )

    wp = warp()
    dev = mesh.points.device
    nz, ny, nx = grid.shape
    first, last = rows
    n = last - first + 1
    h = grid.voxel
    band = float(domain.shell + band_voxels * h)
    head = [wp.uint64(mesh.id), _vec3(grid.origin), _vec3((h,) * 3)]
    length = float((nx + 1) * h)
    jitter = wp.vec2(1.234567e-4 * h, 2.345678e-4 * h)  # rows off every edge and vertex
    counts = wp.zeros((n, ny), dtype=int, device=dev)
    offsets = wp.zeros((n, ny), dtype=int, device=dev)
    crossings = wp.zeros(1, dtype=float, device=dev)
    tail = [length, jitter, offsets, 0]
    launch_z(row_crossings_kernel, (n, ny), head, tail, [counts, crossings], dev, z0=first)
    offsets, total = _starts(counts, dev)
    crossings = wp.zeros(max(1, total), dtype=float, device=dev)
    tail = [length, jitter, offsets, 1]
    launch_z(row_crossings_kernel, (n, ny), head, tail, [counts, crossings], dev, z0=first)
    block = 4
    nb = tuple(-(-m // block) for m in (n, ny, nx))
    corners = domain.vertices[domain.faces].astype(np.float32)
    triangles = wp.array(corners, dtype=wp.vec3, device=dev)
    geometry = [wp.uint64(mesh.id), triangles, _vec3(grid.origin), _vec3((h,) * 3)]
    block_counts = wp.zeros(nb, dtype=int, device=dev)
    block_offsets = wp.zeros(nb, dtype=int, device=dev)
    faces = wp.zeros(1, dtype=int, device=dev)
    reaches = wp.zeros(1, dtype=float, device=dev)
    planes = wp.zeros(1, dtype=wp.vec4, device=dev)
    for fill in (0, 1):
        if fill:
            block_offsets, total = _starts(block_counts, dev)
            total = max(1, total)
            faces = wp.zeros(total, dtype=int, device=dev)
            reaches = wp.zeros(total, dtype=float, device=dev)
            planes = wp.zeros(total, dtype=wp.vec4, device=dev)
        launch_z(
            block_faces_kernel, nb, geometry, [block, band, first, block_offsets, fill],
            [block_counts, faces, reaches, planes], dev,
        )  # fmt: skip
    buffer = wp.empty(DISTANCE_HEADER + n * ny * nx, dtype=float, device=dev)
    header = np.zeros(DISTANCE_HEADER, dtype=np.float32)
    header[:9] = (*grid.origin, h, band, first, n, ny, nx)
    wp.copy(buffer, wp.array(header, dtype=float, device=dev), count=DISTANCE_HEADER)
    values = wp.array(
        ptr=buffer.ptr + DISTANCE_HEADER * 4, shape=(n, ny, nx), dtype=float, device=dev,
        deleter=None,
    )  # fmt: skip
    launch_z(
        mesh_distance_kernel,
        (n, ny),
        geometry,
        [
            band,
            offsets,
            counts,
            crossings,
            block,
            block_offsets,
            block_counts,
            faces,
            reaches,
            planes,
            1.0e-3 * h,
        ],
        [values],
        dev,
        z0=first,
    )
    return buffer


def _starts(counts, device):
    """Where each entry's items start in a packed list of ``counts`` (exclusive prefix sum, a
    Warp array on ``device``) and the items in all (one copy of ``counts`` to the host)."""
    c = counts.numpy().ravel()
    starts = np.concatenate([[0], np.cumsum(c)[:-1]]).astype(np.int32).reshape(counts.shape)
    return warp().array(starts, dtype=int, device=device), int(c.sum())


def solid_field(
    lattice: Lattice,
    domain: Domain,
    grid: Grid,
    *,
    level: float,
    device: str = "cpu",
    out=None,
    z0: int = 0,
):
    """Evaluate the lattice's solid function on ``grid``.

    Parameters
    ----------
    lattice : Lattice
    domain : Domain
    grid : Grid
    level : float
        Network level ``c`` or sheet half-thickness ``t`` (dimensionless, in units of ``phi``).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
        Where to create the field (ignored when ``out`` is given).
    out : wp.array3d float32, optional
        Caller-owned output of shape ``grid.shape`` (or a brick's ``(nz, ny, nx)``); its device
        is used.
    z0 : int
        Grid z index of the output's first row (a brick of a tiled run).

    Returns
    -------
    field : wp.array3d float32 [z, y, x]
        Solid function (dimensionless; ``<= 0`` is solid).
    """
    from kernels.fields import solid_field_kernel

    wp = warp()
    if out is None:
        out = wp.empty(grid.shape, dtype=float, device=resolve_device(device))
    elif tuple(out.shape[1:]) != tuple(grid.shape[1:]) or z0 + out.shape[0] > grid.shape[0]:
        raise ValueError(f"out has shape {tuple(out.shape)}, the grid is {grid.shape}")
    size, mesh = _domain_args(domain, out.device, grid, (z0, z0 + out.shape[0] - 1), lattice)
    inv_cell = _vec3([1.0 / a for a in lattice.cell_size])
    _launch_grid(
        functools.partial(solid_field_kernel, lattice.surface, lattice.kind, _domain_name(domain)),
        out.shape,
        [_vec3(grid.origin), _vec3((grid.voxel,) * 3)],
        [
            inv_cell,
            float(level),
            terms_array(lattice.terms, out.device),
            size,
            mesh,
            2.0 * math.pi / min(lattice.cell_size),
            x_axis_table(lattice, grid, out.device),
        ],
        [out],
        out.device,
        z0=z0,
    )
    return out


def lattice_terms(
    lattice: Lattice, domain: Domain, grid: Grid, *, device: str = "cpu", rows=None, z0: int = 0
):
    """The solid function's two terms on ``grid`` (or on ``rows`` rows from grid row ``z0``):
    the solid kind of ``phi`` at level 0 and the domain's signed distance.

    For a uniform lattice they give the solid function at every level
    (:func:`level_counts`), so the level for a porosity is found from one evaluation.

    Returns
    -------
    lattice, distance : wp.array3d float32 [z, y, x]
        ``kind(phi, 0)`` (dimensionless) and the signed distance [mm].
    """
    from kernels.fields import lattice_terms_kernel

    wp = warp()
    shape = grid.shape if rows is None else (rows, *grid.shape[1:])
    dev = resolve_device(device)
    a = wp.empty(shape, dtype=float, device=dev)
    d = wp.empty(shape, dtype=float, device=dev)
    size, mesh = _domain_args(domain, dev, grid, (z0, z0 + shape[0] - 1), lattice)
    _launch_grid(
        functools.partial(
            lattice_terms_kernel, lattice.surface, lattice.kind, _domain_name(domain)
        ),
        shape,
        [_vec3(grid.origin), _vec3((grid.voxel,) * 3)],
        [
            _vec3([1.0 / a for a in lattice.cell_size]),
            terms_array(lattice.terms, dev),
            size,
            mesh,
            x_axis_table(lattice, grid, dev),
        ],
        [a, d],
        dev,
        z0=z0,
    )
    return a, d


def level_counts(
    terms, lattice: Lattice, grid: Grid, levels, *, row0: int = 0, rows: int | None = None
) -> np.ndarray:
    """``[domain, solid at each of three levels]`` volumes (voxels) from :func:`lattice_terms`:
    for each level bitwise :func:`voxel_porosity`'s of the field evaluated at that level.

    Parameters
    ----------
    terms : (wp.array3d, wp.array3d)
        :func:`lattice_terms` of the grid or of a brick (with halo rows before ``row0``).
    levels : (3,) float
    row0, rows : int
        As :func:`voxel_porosity`.

    Returns
    -------
    (4,) float64
    """
    from kernels.fields import level_counts_kernel

    wp = warp()
    a, d = terms
    if len(levels) != 3:
        raise ValueError(f"level_counts takes three levels, got {len(levels)}")
    counts = wp.zeros(4, dtype=wp.float64, device=a.device)
    launch_z(
        level_counts_kernel,
        (a.shape[0] - row0 if rows is None else rows, a.shape[1]),
        [a, d, _vec3((grid.voxel,) * 3)],
        [_vec3(levels), 2.0 * math.pi / min(lattice.cell_size)],
        [counts],
        a.device,
        private=True,
        row0=row0,
    )
    return counts.numpy()


def field_from_terms(terms, lattice: Lattice, grid: Grid, *, level: float, out=None):
    """The solid function at ``level`` from :func:`lattice_terms` (bitwise :func:`solid_field`'s;
    no surface is evaluated again), into ``out`` (a new array by default)."""
    from kernels.fields import field_from_terms_kernel

    a, d = terms
    if out is None:
        out = warp().empty_like(a)
    _launch_grid(
        field_from_terms_kernel,
        a.shape,
        [a, d],
        [float(level), 2.0 * math.pi / min(lattice.cell_size), grid.voxel],
        [out],
        a.device,
    )
    return out


def voxel_porosity(
    field, domain: Domain, grid: Grid, *, z0: int = 0, row0: int = 0, rows: int | None = None
) -> VoxelPorosity:
    """Domain and solid volume of ``field``, in voxels (on the field's device).

    Parameters
    ----------
    field : wp.array3d float32 [z, y, x]
        Solid function on ``grid`` (or on a brick of it, whose row ``row0`` is grid row ``z0``).
    z0 : int
        Grid row of the first row counted.
    row0 : int
        Row of ``field`` counted first; the rows before it (a brick's halo) only give the
        field's slope, so a brick's counts equal the whole grid's on those rows.
    rows : int, optional
        Count only ``rows`` rows from ``row0`` (a brick leaves its shared top plane to the
        next); default: to the end of ``field``.
    """
    from kernels.fields import porosity_counts_kernel

    wp = warp()
    counts = wp.zeros(2, dtype=wp.float64, device=field.device)
    extent = (z0 - row0, z0 - row0 + field.shape[0] - 1)
    size, mesh = _domain_args(domain, field.device, grid, extent)
    launch_z(
        porosity_counts_kernel(_domain_name(domain)),
        (field.shape[0] - row0 if rows is None else rows, field.shape[1]),
        [field, _vec3(grid.origin), _vec3((grid.voxel,) * 3)],
        [size, mesh],
        [counts],
        field.device,
        private=True,
        z0=z0,
        row0=row0,
    )
    inside, solid = (float(v) for v in counts.numpy())
    return VoxelPorosity(inside=inside, solid=solid)


def terms_array(terms: tuple, device: str):
    """Periodic-surface terms as a ``(K, 6)`` Warp array on ``device`` (``(0, 6)`` if none)."""
    data = np.asarray(terms, dtype=np.float32).reshape(-1, 6)
    return warp().array(data, dtype=float, device=device)


def map_args(m, device):
    """(array, origin vec3, inverse spacing vec3) of a :class:`SampledField` for a kernel."""
    wp = warp()
    return (wp.array(m.values, dtype=float, device=device), _vec3(m.origin), _vec3(m.inv_spacing))


@dataclass(frozen=True)
class GradedInputs:
    """Everything a graded-field launch needs besides the level offset (see ``graded_field``).

    Attributes
    ----------
    target : SampledField
        Target porosity.
    phase_origin, phase_spacing : (3,) float [mm]
    phase : (nz, ny, nx, 3) float32
        Lattice coordinate in cells.
    table, table2 : (T,) float
        Level vs porosity of the surface and of the blend's second surface.
    norms : (2,) float
        Scales of the two solid functions (standard deviation of phi over a unit cell).
    """

    target: object
    phase_origin: tuple
    phase_spacing: tuple
    phase: np.ndarray
    table: np.ndarray
    table2: np.ndarray
    norms: tuple


def graded_field(
    lattice: Lattice,
    domain: Domain,
    grid: Grid,
    inputs: GradedInputs,
    offset,
    *,
    device: str = "cpu",
    out=None,
    z0: int = 0,
):
    """Evaluate a graded / hybrid / hierarchical lattice's solid function on ``grid``.

    Parameters
    ----------
    lattice, domain, grid
    inputs : GradedInputs
    offset : SampledField
        Porosity offset added to the target (closed-loop correction; 0 for none).
    device : str
        Where to create the field (ignored when ``out`` is given).
    out : wp.array3d float32, optional
        Whole grid, or a brick starting at grid row ``z0``.
    z0 : int

    Returns
    -------
    field : wp.array3d float32 [z, y, x]
    """
    from kernels.grading import graded_field_kernel

    wp = warp()
    if out is None:
        out = wp.empty(grid.shape, dtype=float, device=resolve_device(device))
    dev = out.device
    size, mesh = _domain_args(domain, dev, grid, (z0, z0 + out.shape[0] - 1), lattice)
    blend = (lattice.blend.surface, lattice.blend.direction) if lattice.blend else None
    kernel = graded_field_kernel(
        lattice.surface, lattice.kind, _domain_name(domain), blend, lattice.fractal is not None
    )
    inv_phase = _vec3([1.0 / h for h in inputs.phase_spacing])
    b = lattice.blend
    fr = lattice.fractal
    launch_z(
        kernel,
        out.shape,
        [_vec3(grid.origin), _vec3((grid.voxel,) * 3)],
        [
            *map_args(inputs.target, dev),
            *map_args(offset, dev),
            wp.array(inputs.phase, dtype=wp.vec3, device=dev),
            _vec3(inputs.phase_origin),
            inv_phase,
            wp.array(inputs.table, dtype=float, device=dev),
            wp.array(inputs.table2, dtype=float, device=dev),
            wp.vec2(*inputs.norms),
            wp.vec2(b.position, b.width) if b else wp.vec2(0.0, 1.0),
            wp.vec2(float(fr.ratio), fr.amplitude) if fr else wp.vec2(1.0, 0.0),
            terms_array(lattice.terms, dev),
            size,
            mesh,
            2.0 * math.pi / lattice.min_cell_size,
            float(domain.shell),
        ],
        [out],
        dev,
        z0=z0,
    )
    return out


@dataclass(frozen=True)
class RegionPorosity:
    """Porosity per region of a box grid over the domain.

    Attributes
    ----------
    region_size : (3,) float [mm]
    counts : (3,) int
        Regions along x, y, z.
    volume : (R,) float
        Domain volume per region, in voxels (regions ordered x fastest, then y, then z).
    achieved, target : (R,) float
        Achieved and (volume-weighted mean) target porosity per region; NaN where empty.
    """

    region_size: tuple
    counts: tuple
    volume: np.ndarray
    achieved: np.ndarray
    target: np.ndarray

    @classmethod
    def from_sums(cls, sums: np.ndarray, region_size, counts) -> RegionPorosity:
        """From the per-region ``[domain, solid, target x domain]`` volumes (voxels), which
        add up across bricks."""
        with np.errstate(invalid="ignore", divide="ignore"):
            achieved = 1.0 - sums[:, 1] / sums[:, 0]
            target = sums[:, 2] / sums[:, 0]
        return cls(
            region_size=tuple(region_size),
            counts=tuple(counts),
            volume=sums[:, 0],
            achieved=achieved,
            target=target,
        )

    def bounds(self, r: int) -> tuple:
        """((x0, y0, z0), (x1, y1, z1)) mm of region ``r`` in the domain's frame."""
        nx, ny, _ = self.counts
        ix, iy, iz = r % nx, (r // nx) % ny, r // (nx * ny)
        lo = tuple(float(i * s) for i, s in zip((ix, iy, iz), self.region_size, strict=True))
        hi = tuple(float((i + 1) * s) for i, s in zip((ix, iy, iz), self.region_size, strict=True))
        return lo, hi


def region_sums(
    field,
    domain: Domain,
    grid: Grid,
    target,
    region_size,
    *,
    z0: int = 0,
    row0: int = 0,
    rows: int | None = None,
) -> tuple[np.ndarray, tuple, tuple]:
    """Per region ``[domain, solid, target x domain]`` volumes in voxels ``(R, 3)``, the region
    size (mm) and the region counts (x, y, z), of ``field`` (for a brick: ``rows`` rows from
    its row ``row0``, which is grid row ``z0``, as in :func:`voxel_porosity`)."""
    sums, _, rs, counts = _region_pass(field, domain, grid, target, region_size, z0, row0, rows)
    return sums, rs, counts


def region_and_voxel_sums(
    field,
    domain: Domain,
    grid: Grid,
    target,
    region_size,
    *,
    z0: int = 0,
    row0: int = 0,
    rows: int | None = None,
) -> tuple[np.ndarray, VoxelPorosity]:
    """:func:`region_sums`' ``(R, 3)`` volumes and :func:`voxel_porosity`'s, both bitwise, from
    one pass over the field (parameters as theirs)."""
    sums, totals, _, _ = _region_pass(
        field, domain, grid, target, region_size, z0, row0, rows, whole=True
    )
    return sums, VoxelPorosity(inside=float(totals[0]), solid=float(totals[1]))


def _region_pass(field, domain, grid, target, region_size, z0, row0, rows, *, whole=False):
    """(region sums, whole-field totals or zeros, region size, region counts): one launch of
    :func:`kernels.grading.region_porosity_kernel` in z slabs (the slabs :func:`voxel_porosity`
    uses, so the totals add up in its order)."""
    from kernels.grading import region_porosity_kernel

    wp = warp()
    dev = field.device
    rs, counts = region_grid(domain, region_size)
    sums = wp.zeros((counts[0] * counts[1] * counts[2], 3), dtype=wp.float64, device=dev)
    totals = wp.zeros(2, dtype=wp.float64, device=dev)
    size, mesh = _domain_args(domain, dev, grid, (z0 - row0, z0 - row0 + field.shape[0] - 1))
    launch_z(
        region_porosity_kernel(_domain_name(domain)),
        (field.shape[0] - row0 if rows is None else rows, field.shape[1]),
        [field, _vec3(grid.origin), _vec3((grid.voxel,) * 3)],
        [*map_args(target, dev), _vec3(rs), wp.vec3i(*counts), size, mesh, float(domain.shell),
         int(whole)],
        [sums, totals],
        dev,
        private=True,
        z0=z0,
        row0=row0,
    )  # fmt: skip
    return sums.numpy(), totals.numpy(), rs, counts


def region_grid(domain: Domain, region_size) -> tuple[tuple, tuple]:
    """(region size (3,) mm, region counts along x, y, z) of the boxes over the domain."""
    rs = _triple_size(region_size)
    counts = tuple(
        max(1, int(math.ceil(s / r - 1e-9))) for s, r in zip(domain.size, rs, strict=True)
    )
    return rs, counts


def _triple_size(v):
    if isinstance(v, (int, float)):
        v = (v, v, v)
    out = tuple(float(x) for x in v)
    if len(out) != 3 or any(not x > 0 for x in out):
        raise ValueError(f"region size must be positive (one value or x y z), got {v!r} mm")
    return out
