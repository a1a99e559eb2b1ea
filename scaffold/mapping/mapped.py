"""TPMS cells mapped into irregular hexahedral meshes (Shi et al. 2018, section III.B).

Every 8-node hexahedron is the image of the natural cube ``[-1, 1]^3`` under the trilinear map of
:mod:`kernels.hexmap` (corner order documented there: VTK's). One TPMS unit cell (or ``n`` along
each natural axis) fills each element, so cells stretch and bend with the mesh and the pore size
follows the local element size.

Why the result is one seamless body: the TPMS is evaluated at ``q = pi n (xi + 1)``, so on a
shared face the two elements see ``q`` and ``q + 2 pi n`` along the face's normal axis (the same
value: the surfaces are ``2 pi``-periodic) and identical tangential coordinates *provided their
node orders agree across the face* (:func:`face_orientation_mismatches` counts faces where they do
not). The level (network ``c`` or sheet ``t``) is a nodal field interpolated with the same shape
functions, so it agrees on shared faces too. Faces on the mesh's outside close the solid off, and
voxels outside every element are void: marching cubes of a continuous field that is positive
around the part gives one closed surface.

Stages: check the elements (a non-positive or near-zero Jacobian determinant anywhere refuses the
mesh, naming the element) -> choose each element's level from its porosity target, weighting the
unit cell by ``det J`` so that distortion is accounted for -> evaluate the field on a voxel grid
(Warp, BVH of element boxes) -> correct each element's level on its measured voxel porosity,
loose solid pieces removed on every pass -> marching cubes -> report, per element, target and
achieved porosity.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scaffold.design.specs import Grid
from scaffold.design.surfaces import KIND_NAMES, SURFACE_NAMES
from scaffold.mapping.hexmesh import (
    EDGES,
    HexMesh,
    _warp_mesh,
    boundary_faces,
    check_elements,
    element_quality,
    element_volumes,
    face_orientation_mismatches,
)

ELEMENT_TOLERANCE = 0.005
"""Per-element voxel porosity is corrected until within this of its target (when reachable)."""

MAX_LEVEL_CORRECTIONS = 10
LEVEL_SAMPLES_LOG2 = 14
"""2^this quasi-random natural samples per cell for the det-J-weighted level choice."""


# --- the mapped field ----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class MappedDesign:
    """TPMS cells mapped into a hexahedral mesh.

    Attributes
    ----------
    surface : str
        One of :data:`scaffold.design.surfaces.SURFACE_NAMES`.
    kind : {'network', 'sheet'}
    cells_per_element : (3,) int
        TPMS periods along the natural axes alpha, beta, gamma of every element.
    terms : tuple
        Periodic-surface terms (Shi et al. eq. 10), only for ``'periodic'``.
    """

    surface: str = "gyroid"
    kind: str = "network"
    cells_per_element: tuple[int, int, int] = (1, 1, 1)
    terms: tuple = field(default=())

    def __post_init__(self):
        if self.surface not in SURFACE_NAMES:
            raise ValueError(f"unknown surface {self.surface!r}; valid: {', '.join(SURFACE_NAMES)}")
        if self.kind not in KIND_NAMES:
            raise ValueError(f"unknown kind {self.kind!r}; valid: {', '.join(KIND_NAMES)}")
        n = self.cells_per_element
        n = (n, n, n) if isinstance(n, int) else tuple(n)
        if len(n) != 3 or any(int(c) != c or c < 1 for c in n):
            raise ValueError(
                f"cells per element must be a positive integer or three, got "
                f"{self.cells_per_element!r}"
            )
        object.__setattr__(self, "cells_per_element", tuple(int(c) for c in n))
        if self.surface == "periodic" and not self.terms:
            raise ValueError("the 'periodic' surface needs at least one term (A hx hy hz lambda p)")
        object.__setattr__(self, "terms", tuple(tuple(float(v) for v in t) for t in self.terms))
        for t in self.terms:
            freq = np.asarray(t[1:4]) / t[4]
            if len(t) == 6 and t[4] != 0 and not np.allclose(freq, np.round(freq)):
                warnings.warn(
                    f"periodic term {t}: h / lambda = {freq.tolist()} is not whole, so the surface "
                    "does not repeat over an element and neighbouring elements will not meet "
                    "(a seam at every face)",
                    stacklevel=3,
                )


def _natural_samples(design: MappedDesign) -> tuple[np.ndarray, np.ndarray]:
    """Scrambled Sobol points (S, 3) over the natural cube and ``phi`` (``|phi|`` for sheets)
    there, S = 2^LEVEL_SAMPLES_LOG2 per cell (quasi-random: no aliasing with the surface's
    symmetry, unlike a regular grid)."""
    from scipy.stats import qmc

    from kernels.hexmap import natural_phi_kernel
    from scaffold.fields.solid import terms_array
    from scaffold.runtime.device import warp

    wp = warp()
    cells = int(np.prod(design.cells_per_element))
    m = LEVEL_SAMPLES_LOG2 + min(int(np.ceil(np.log2(cells))), 3)
    xi = qmc.Sobol(3, scramble=True, seed=12345).random_base2(m) * 2.0 - 1.0
    values = wp.empty(len(xi), dtype=float, device="cpu")
    wp.launch(
        natural_phi_kernel(design.surface),
        dim=len(xi),
        inputs=[
            wp.array(xi.astype(np.float32), dtype=wp.vec3, device="cpu"),
            wp.vec3(*(float(c) for c in design.cells_per_element)),
            terms_array(design.terms, "cpu"),
        ],
        outputs=[values],
        device="cpu",
    )
    phi = values.numpy().astype(np.float64)
    return xi, (np.abs(phi) if design.kind == "sheet" else phi)


def distortion_levels(
    mesh: HexMesh, design: MappedDesign, porosity: np.ndarray, *, device: str = "cpu"
) -> np.ndarray:
    """Level per element that gives ``porosity`` in physical space.

    The void fraction of a mapped element is ``int void(xi) det J(xi) dxi / int det J dxi``: the
    unit cell's natural samples are weighted by the element's ``det J`` there, and the level is
    the weighted ``(1 - porosity)`` quantile of ``phi`` (of ``|phi|`` for sheets), taken on
    :data:`LEVEL_SAMPLES_LOG2` quasi-random points and corrected by the difference between the
    same samples' unweighted quantile and the fine unit-cell calibration. For a parallelepiped
    (constant ``det J``) this is exactly the unit-cell calibration.

    Returns
    -------
    (E,) float64
    """
    from kernels.hexmap import detj_samples
    from scaffold.fields.calibration import calibrate
    from scaffold.runtime.device import resolve_device, warp

    wp = warp()
    dev = resolve_device(device)
    porosity = np.asarray(porosity, dtype=np.float64)
    xi, values = _natural_samples(design)
    order = np.argsort(values, kind="stable")
    values = values[order]
    verts, cells = _warp_mesh(mesh, dev)
    levels = np.empty(mesh.n_elements)
    chunk = max(1, 4_000_000 // len(xi))
    xi_w = wp.array(xi[order].astype(np.float32), dtype=wp.vec3, device=dev)
    for start in range(0, mesh.n_elements, chunk):
        stop = min(start + chunk, mesh.n_elements)
        sub = HexMesh(points=mesh.points, cells=mesh.cells[start:stop])
        _, sub_cells = _warp_mesh(sub, dev)
        dets = wp.empty((stop - start, len(xi)), dtype=float, device=dev)
        wp.launch(
            detj_samples,
            dim=dets.shape,
            inputs=[verts, sub_cells, xi_w],
            outputs=[dets],
            device=dev,
        )
        w = np.maximum(dets.numpy().astype(np.float64), 0.0)
        cum = np.cumsum(w, axis=1)
        cum /= cum[:, -1:]
        for e in range(stop - start):
            levels[start + e] = np.interp(1.0 - porosity[start + e], cum[e], values)
    del cells
    # Difference estimator: the samples' own (unweighted) quantile minus the fine calibration
    # table is their discretisation error, the same with or without weights to first order.
    plain = np.interp(1.0 - porosity, (np.arange(len(values)) + 1.0) / len(values), values)
    cal = calibrate(design.surface, design.kind, design.terms)
    return levels - plain + cal.level_for(porosity)


def nodal_levels(mesh: HexMesh, levels: np.ndarray) -> np.ndarray:
    """A nodal level field whose element means (of the 8 corners) equal ``levels``.

    The minimum change from the plain average of the elements at each node (least squares,
    scipy's LSQR): continuous across faces, and equal to ``levels`` where they are uniform.

    Returns
    -------
    (V,) float64
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import lsqr

    nv, ne = len(mesh.points), mesh.n_elements
    rows = np.repeat(np.arange(ne), 8)
    a = csr_matrix((np.full(ne * 8, 0.125), (rows, mesh.cells.ravel())), shape=(ne, nv))
    count = np.bincount(mesh.cells.ravel(), minlength=nv).astype(np.float64)
    avg = np.bincount(mesh.cells.ravel(), np.repeat(levels, 8), nv) / np.maximum(count, 1)
    rhs = levels - a @ avg
    if np.abs(rhs).max() < 1e-12:
        return avg
    d = lsqr(a, rhs, atol=1e-10, btol=1e-10, iter_lim=2000)[0]
    return avg + d


@dataclass(frozen=True)
class MappedField:
    """The solid function of a mapped design on a voxel grid.

    Attributes
    ----------
    field : (nz, ny, nx) float32
        Solid function [z, y, x] (``<= 0`` solid).
    grid : Grid
    element : (nz, ny, nx) int32
        Element of each node (-1 outside the mesh).
    inside_fraction : (nz, ny, nx) float32
        Fraction of each node's voxel inside the mesh.
    inside : (E,) float64
        Per element: voxel volume inside it (in voxels).
    achieved : (E,) float64
        Per element: voxel porosity.
    levels : (E,) float64
        Per element level (the element mean of the nodal level field).
    node_level : (V,) float64
        The nodal level field the field was evaluated with (interpolated by the shape functions).
    islands : scaffold.fields.islands.Islands
        Loose solid pieces found (and removed from ``field`` unless kept).
    """

    field: np.ndarray
    grid: Grid
    element: np.ndarray
    inside_fraction: np.ndarray
    inside: np.ndarray
    achieved: np.ndarray
    levels: np.ndarray
    node_level: np.ndarray
    islands: object


def _grid_for(mesh: HexMesh, voxel: float) -> Grid:
    lo, hi = mesh.bounds
    n = np.ceil((hi - lo) / voxel - 1e-9).astype(int) + 5  # two nodes of padding each side
    origin = tuple(float(v) for v in lo - 2 * voxel)
    return Grid(origin=origin, voxel=float(voxel), shape=(int(n[2]), int(n[1]), int(n[0])))


class _FieldEvaluator:
    """Holds the device arrays of one mesh and evaluates the field for given element levels."""

    def __init__(self, mesh: HexMesh, design: MappedDesign, grid: Grid, device: str):
        from scaffold.fields.solid import terms_array
        from scaffold.runtime.device import warp

        wp = warp()
        self.wp, self.mesh, self.design, self.grid, self.device = wp, mesh, design, grid, device
        self.verts, self.cells = _warp_mesh(mesh, device)
        self.boundary = wp.array(boundary_faces(mesh), dtype=wp.int32, device=device)
        h = grid.voxel
        self.pad = 1.5 * h
        lower = wp.empty(mesh.n_elements, dtype=wp.vec3, device=device)
        upper = wp.empty(mesh.n_elements, dtype=wp.vec3, device=device)
        from kernels.hexmap import element_bounds

        wp.launch(
            element_bounds,
            dim=mesh.n_elements,
            inputs=[self.verts, self.cells, self.pad],
            outputs=[lower, upper],
            device=device,
        )
        self.lower, self.upper = lower, upper
        self.bvh = wp.Bvh(lower, upper)
        self.terms = terms_array(design.terms, device)
        lo, hi = mesh.bounds
        edge = _min_edge(mesh)
        self.tol = max(1e-4 * h, 2e-6 * float(np.abs(np.concatenate([lo, hi])).max()))
        self.eps = 1e-3 * 2 * math.pi * max(design.cells_per_element) * h / edge
        self.field = wp.empty(grid.shape, dtype=float, device=device)
        self.element = wp.empty(grid.shape, dtype=wp.int32, device=device)
        self.inside = wp.empty(grid.shape, dtype=float, device=device)

    def evaluate(self, node_level: np.ndarray):
        from kernels.hexmap import mapped_field_kernel

        wp, g = self.wp, self.grid
        wp.launch(
            mapped_field_kernel(self.design.surface, self.design.kind),
            dim=g.shape,
            inputs=[
                self.verts,
                self.cells,
                self.boundary,
                wp.array(node_level.astype(np.float32), dtype=float, device=self.device),
                self.bvh.id,
                wp.vec3(*g.origin),
                wp.vec3(g.voxel, g.voxel, g.voxel),
                wp.vec3(*(float(c) for c in self.design.cells_per_element)),
                self.terms,
                float(self.pad),
                float(self.tol),
                float(self.eps),
            ],
            outputs=[self.field, self.element, self.inside],
            device=self.device,
        )

    def counts(self) -> np.ndarray:
        """(E, 2) float64: [inside, solid] voxel volume per element."""
        return element_counts(
            self.field, self.element, self.inside, self.grid, self.mesh.n_elements
        )


def element_counts(
    field, element, inside_fraction, grid: Grid, n_elements: int, *, device: str | None = None
) -> np.ndarray:
    """Per element ``[inside, solid]`` voxel volume of a field (Warp kernel).

    Parameters
    ----------
    field : (nz, ny, nx) float32 (ndarray or Warp array)
    element : (nz, ny, nx) int32
    inside_fraction : (nz, ny, nx) float32
    grid : Grid
    n_elements : int
    device : str, optional
        Where to count NumPy inputs (default: the Warp arrays' device, or the CPU).

    Returns
    -------
    (E, 2) float64 [voxels]
    """
    from kernels.hexmap import element_porosity_counts
    from scaffold.runtime.device import warp

    wp = warp()
    dev = device or getattr(field, "device", "cpu")

    def on_device(a, dtype):
        return wp.array(a, dtype=dtype, device=dev) if isinstance(a, np.ndarray) else a

    counts = wp.zeros((n_elements, 2), dtype=wp.float64, device=dev)
    wp.launch(
        element_porosity_counts,
        dim=grid.shape,
        inputs=[
            on_device(field, float),
            on_device(element, wp.int32),
            on_device(inside_fraction, float),
            float(grid.voxel),
        ],
        outputs=[counts],
        device=dev,
    )
    return counts.numpy()


def _min_edge(mesh: HexMesh) -> float:
    c = mesh.corners
    return float(np.linalg.norm(c[:, EDGES[:, 0]] - c[:, EDGES[:, 1]], axis=2).min())


def _porosity(counts: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts[:, 0] > 0, 1.0 - counts[:, 1] / counts[:, 0], np.nan)


def check_mapped_resolution(mesh: HexMesh, design: MappedDesign, voxel: float) -> None:
    """Refuse fewer than 4 voxels across the smallest mapped cell, warn under 8."""
    from scaffold.generation.generate import MIN_VOXELS_PER_CELL, WARN_VOXELS_PER_CELL

    cell = _min_edge(mesh) / max(design.cells_per_element)
    per_cell = cell / voxel
    if per_cell < MIN_VOXELS_PER_CELL:
        raise ValueError(
            f"{per_cell:.1f} voxels across the smallest mapped cell ({cell:.3g} mm) is too few "
            f"(at least {MIN_VOXELS_PER_CELL}): use --voxel {cell / WARN_VOXELS_PER_CELL:.3g} or "
            "smaller"
        )
    if per_cell < WARN_VOXELS_PER_CELL:
        warnings.warn(
            f"only {per_cell:.1f} voxels across the smallest mapped cell: walls and porosity "
            "there will be coarse (8 or more recommended)",
            stacklevel=3,
        )


def mapped_field(
    mesh: HexMesh,
    design: MappedDesign,
    *,
    voxel: float,
    porosity=None,
    device: str = "cpu",
    keep_islands: bool = False,
    progress: Callable[[str], None] | None = None,
) -> MappedField:
    """Evaluate the mapped TPMS on a voxel grid, with each element's porosity on target.

    Parameters
    ----------
    mesh : HexMesh
        Checked here (see :func:`check_elements`).
    design : MappedDesign
    voxel : float [mm]
        Node spacing of the grid covering the mesh.
    porosity : float or (E,) float, optional
        Targets; default the mesh's own (``mesh.porosity``).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    keep_islands : bool
        Keep solid pieces not connected to the main body (by default they are removed inside
        the level-correction loop, so the porosity is met without them).

    Returns
    -------
    MappedField
    """
    from scaffold.fields.calibration import calibrate
    from scaffold.fields.islands import remove_islands
    from scaffold.generation.generate import check_memory
    from scaffold.runtime.device import resolve_device

    voxel = float(voxel)
    if not (voxel > 0) or not math.isfinite(voxel):
        raise ValueError(f"voxel size must be positive, got {voxel!r} mm")
    dev = resolve_device(device)
    targets = _targets(mesh, porosity)
    check_elements(mesh, device=dev)
    mismatched = face_orientation_mismatches(mesh)
    if len(mismatched):
        a, b = (int(v) for v in mismatched[0])
        warnings.warn(
            f"{len(mismatched)} shared face(s) of {mesh.source or 'the mesh'} are oriented "
            f"differently by their two elements (first: elements {a} and {b}); the TPMS is cut "
            "there (a seam). Use a mesh whose elements share node order (e.g. a structured one)",
            stacklevel=2,
        )
    check_mapped_resolution(mesh, design, voxel)
    grid = _grid_for(mesh, voxel)
    check_memory(grid)

    cal = calibrate(design.surface, design.kind, design.terms)
    lo, hi = cal.reachable
    for e in np.nonzero(~((targets >= lo) & (targets <= hi)))[0][:1]:
        raise ValueError(
            f"element {int(e)}{' of ' + mesh.source if mesh.source else ''} asks for porosity "
            f"{targets[e]:g}, outside what a {design.surface} {design.kind} reaches "
            f"({lo:.2f}-{hi:.2f})"
        )
    if progress:
        progress("levels")
    levels = distortion_levels(mesh, design, targets, device=dev)
    level_lo, level_hi = float(cal.level_for(min(hi + 0.02, 1))), float(cal.level_for(lo - 0.02))

    if progress:
        progress("field")
    ev = _FieldEvaluator(mesh, design, grid, dev)
    slope = np.array([cal.slope(float(p)) for p in targets])
    achieved = None
    counts = None
    # which element holds each node, and how much of its voxel is inside, depend on the geometry
    # alone: one evaluation fills them (the arrays start uninitialised, which on CUDA is garbage)
    ev.evaluate(
        np.clip(nodal_levels(mesh, levels), min(level_lo, level_hi), max(level_lo, level_hi))
    )
    inside_host = ev.inside.numpy()
    element = ev.element.numpy()

    def run(nodal):
        """Evaluate, remove loose pieces (unless kept), count per element."""
        ev.evaluate(nodal)
        host = ev.field.numpy()
        islands = remove_islands(host, grid, keep=keep_islands)
        counts = element_counts(host, element, inside_host, grid, mesh.n_elements, device=dev)
        return host, islands, counts

    best = None
    damp = np.ones(mesh.n_elements)
    previous = np.zeros(mesh.n_elements)
    for _ in range(MAX_LEVEL_CORRECTIONS + 1):
        nodal = np.clip(
            nodal_levels(mesh, levels), min(level_lo, level_hi), max(level_lo, level_hi)
        )
        host, islands, counts = run(nodal)
        achieved = _porosity(counts)
        error = targets - achieved
        ok = np.isfinite(error)
        worst = float(np.abs(error[ok]).max()) if ok.any() else 0.0
        if best is None or worst < best[0]:
            best = (worst, levels.copy(), nodal)
        if worst <= ELEMENT_TOLERANCE:
            break
        # Neighbours share nodes and loose pieces come and go, so an element's response is not
        # its own alone: halve its step each time its error changes sign (no oscillation).
        damp = np.where(np.sign(error) * np.sign(previous) < 0, 0.5 * damp, damp)
        previous = np.where(ok, error, 0.0)
        levels = levels + np.where(ok, damp * slope * error, 0.0)
    if best[0] < worst:
        levels, nodal = best[1], best[2]
        host, islands, counts = run(nodal)
        achieved = _porosity(counts)
    return MappedField(
        field=host,
        grid=grid,
        element=element,
        inside_fraction=inside_host,
        inside=counts[:, 0],
        achieved=achieved,
        levels=levels,
        node_level=nodal,
        islands=islands,
    )


def _targets(mesh: HexMesh, porosity) -> np.ndarray:
    if porosity is None:
        if mesh.porosity is None:
            raise ValueError(
                f"no porosity target: {mesh.source or 'the mesh'} carries no per-element "
                "'porosity' cell data, so give --porosity"
            )
        return mesh.porosity.copy()
    return mesh.with_porosity(porosity).porosity


def generate_mapped(
    mesh: HexMesh,
    design: MappedDesign,
    *,
    voxel: float,
    porosity=None,
    device: str = "cpu",
    keep_islands: bool = False,
    mesher: str | None = None,
    progress: Callable[[str], None] | None = None,
):
    """A closed scaffold of TPMS cells mapped into ``mesh``, with a report.

    Parameters
    ----------
    mesh : HexMesh
    design : MappedDesign
    voxel : float [mm]
    porosity : float or (E,) float, optional
        Per-element targets; default ``mesh.porosity``.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    keep_islands : bool
    mesher : {'skimage', 'vtk', 'fused', 'warp'}, optional
    progress : callable(str), optional

    Returns
    -------
    scaffold.generation.generate.Result
        Mesh and report. Besides the keys of :func:`scaffold.generation.generate.generate` the
        report holds ``elements`` (``index``, ``target``, ``achieved``, ``volume_mm3``, ``level``,
        ``scaled_jacobian``), ``element_error_max`` and ``element_error_worst``.
    """
    from scaffold.runtime.device import resolve_device

    timings = {}
    dev = resolve_device(device)
    if progress is not None:
        progress("check")
    t = time.perf_counter()
    quality = element_quality(mesh, device=dev)
    timings["check"] = time.perf_counter() - t
    t = time.perf_counter()
    mf = mapped_field(
        mesh,
        design,
        voxel=voxel,
        porosity=porosity,
        device=dev,
        keep_islands=keep_islands,
        progress=progress,
    )
    timings["field"] = time.perf_counter() - t
    return finish_mapped(
        mesh,
        design,
        mf,
        _targets(mesh, porosity),
        quality=quality,
        timings=timings,
        device=dev,
        mesher=mesher,
        progress=progress,
    )


def finish_mapped(
    mesh: HexMesh,
    design: MappedDesign,
    mf: MappedField,
    targets: np.ndarray,
    *,
    quality: np.ndarray,
    timings: dict,
    device: str,
    mesher: str | None = None,
    progress: Callable[[str], None] | None = None,
):
    """Marching cubes and the report of a mapped field (see :func:`generate_mapped`)."""
    from scaffold.generation.generate import Result, _versions
    from scaffold.geometry.mesh import check_mesh
    from scaffold.meshing.marching_cubes import default_mesher, marching_cubes
    from scaffold.runtime.device import warp

    def stage(name):
        if progress is not None:
            progress(name)
        return time.perf_counter()

    dev = device
    host = mf.field
    islands = mf.islands
    achieved = mf.achieved

    t = stage("mesh")
    wp = warp()
    field_in = wp.array(host, dtype=float, device=dev) if dev != "cpu" else host
    tri = marching_cubes(field_in, mf.grid, backend=mesher)
    timings["mesh"] = time.perf_counter() - t

    t = stage("measure")
    topo = check_mesh(tri)
    volume = tri.volume_mm3
    vol_e = element_volumes(mesh)
    total = float(vol_e.sum())
    timings["measure"] = time.perf_counter() - t

    err = np.abs(achieved - targets)
    worst = int(np.nanargmax(err)) if np.isfinite(err).any() else -1
    lo, hi = mesh.bounds
    size = hi - lo
    inside = float(mf.inside.sum())
    solid_voxel = float(np.nansum((1 - achieved) * mf.inside))
    elements = [
        {
            "index": i,
            "target": float(targets[i]),
            "achieved": None if not np.isfinite(achieved[i]) else float(achieved[i]),
            "volume_mm3": float(vol_e[i]),
            "level": float(mf.levels[i]),
            "scaled_jacobian": float(quality[i, 2]),
        }
        for i in range(mesh.n_elements)
    ]
    lo_e, hi_e = mesh.corners.min(axis=1), mesh.corners.max(axis=1)
    edges = mesh.corners[:, EDGES[:, 1]] - mesh.corners[:, EDGES[:, 0]]
    mean_edge = float(np.linalg.norm(edges, axis=2).mean())
    report = {
        "surface": design.surface,
        "kind": design.kind,
        "cell_size_mm": [mean_edge / c for c in design.cells_per_element],
        "cells_per_element": list(design.cells_per_element),
        "domain": {
            "shape": "hex-mesh",
            "size_mm": [float(s) for s in size],
            "origin_mm": [float(v) for v in lo],
        },
        "hex_mesh": {
            "source": mesh.source,
            "elements": mesh.n_elements,
            "nodes": int(len(np.unique(mesh.cells))),
            "scaled_jacobian_min": float(quality[:, 2].min()),
            "det_j_min_mm3": float(quality[:, 0].min()),
            "orientation_mismatches": int(len(face_orientation_mismatches(mesh))),
        },
        "voxel_mm": mf.grid.voxel,
        "grid_nodes_zyx": list(mf.grid.shape),
        "porosity_target": float((targets * vol_e).sum() / total),
        "porosity_voxel": 1.0 - solid_voxel / inside if inside else None,
        "porosity_mesh": 1.0 - volume / total,
        "level": float(np.mean(mf.levels)),
        "watertight": topo.watertight,
        "triangles": int(len(tri.faces)),
        "vertices": int(len(tri.vertices)),
        "surface_area_mm2": tri.area_mm2,
        "solid_volume_mm3": volume,
        "domain_volume_mm3": total,
        "euler_number": topo.euler_number,
        "genus": (2 * topo.bodies - topo.euler_number) // 2,
        "bodies": topo.bodies,
        "islands": {
            "count": islands.count,
            "volume_mm3": islands.volume_mm3,
            "removed": islands.removed,
            "cavities": int(getattr(islands, "cavities", 0)),
            "cavity_volume_mm3": float(getattr(islands, "cavity_volume_mm3", 0.0)),
        },
        "elements": elements,
        # the elements are generate's porosity regions here (same row keys, for shared summaries)
        "porosity_regions": [
            {
                "index": e["index"],
                "bounds_mm": [lo_e[e["index"]].tolist(), hi_e[e["index"]].tolist()],
                "target": e["target"],
                "achieved": e["achieved"],
                "volume_fraction": e["volume_mm3"] / total,
            }
            for e in elements
            if e["achieved"] is not None
        ],
        "porosity_region_max_error": float(err[worst]) if worst >= 0 else None,
        "element_error_max": float(err[worst]) if worst >= 0 else None,
        "element_error_worst": worst,
        "device": dev,
        "mesher": mesher or default_mesher(dev),
        "timings_s": timings,
        "versions": _versions(),
    }
    return Result(mesh=tri, report=report)
