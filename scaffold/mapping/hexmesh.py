"""Hexahedral meshes for the mapped scaffold: the 8-node element (VTK corner order,
:mod:`kernels.hexmap`), its trilinear geometry in NumPy, the element checks (Jacobian
determinant, scaled Jacobian, face orientation) and built-in meshes (a structured
lattice, size-adapted meshes).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MIN_SCALED_JACOBIAN = 1e-3
"""An element whose scaled Jacobian (det J / product of tangent lengths) falls to this anywhere
is degenerate (or inverted, at <= 0) and refused."""

MIN_RELATIVE_DET = 1e-4
"""... and so is one whose det J falls to this times ``(longest edge / 2)^3`` (a flattened or
needle-like element, aspect ratio beyond about 1:10^4, which the scaled Jacobian does not see)."""

WARN_SCALED_JACOBIAN = 0.3
"""Elements below this scaled Jacobian get a quality warning (the cells in them are strongly
sheared)."""


# Corner signs in the VTK order (kernels.hexmap documents the same table).
CORNER_SIGNS = np.array(
    [
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    dtype=np.float64,
)

# Corners on each face 2 * axis + side, ordered by the face's two tangential natural axes
# (increasing axis index): (-,-), (+,-), (-,+), (+,+). Equal tuples on both sides of a shared
# face mean the two elements parametrise it the same way.
FACE_CORNERS = []
for _axis in range(3):
    _tangential = [a for a in range(3) if a != _axis]
    for _side in (-1.0, 1.0):
        _row = []
        for _t2 in (-1.0, 1.0):
            for _t1 in (-1.0, 1.0):
                want = {_axis: _side, _tangential[0]: _t1, _tangential[1]: _t2}
                _row.append(
                    next(
                        i for i in range(8) if all(CORNER_SIGNS[i, a] == want[a] for a in range(3))
                    )
                )
        FACE_CORNERS.append(_row)
FACE_CORNERS = np.array(FACE_CORNERS, dtype=np.int64)
"""(6, 4) corner indices of each face (face = 2 * axis + side)."""

EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
"""(12, 2) corner pairs of a hexahedron's edges."""


@dataclass(frozen=True, kw_only=True, eq=False)
class HexMesh:
    """An 8-node hexahedral mesh.

    Attributes
    ----------
    points : (V, 3) float64 [mm]
        Node positions (x, y, z).
    cells : (E, 8) int64
        Corner node indices per element, in the VTK order (see :mod:`kernels.hexmap`).
    porosity : (E,) float64, optional
        Per-element porosity targets (void fraction); ``None`` when the mesh carries none.
    source : str
        Where the mesh came from (a file name, or how it was built), used in messages.
    """

    points: np.ndarray
    cells: np.ndarray
    porosity: np.ndarray | None = None
    source: str = ""

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float64)
        cells = np.asarray(self.cells)
        where = f" in {self.source}" if self.source else ""
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"hex mesh points must be (V, 3) x y z, got shape {pts.shape}{where}")
        if not np.isfinite(pts).all():
            raise ValueError(f"hex mesh has non-finite node coordinates{where}")
        if cells.ndim != 2 or cells.shape[1] != 8 or len(cells) == 0:
            raise ValueError(
                f"hex mesh cells must be (E, 8) corner indices with E >= 1, got shape "
                f"{cells.shape}{where}"
            )
        if not np.issubdtype(cells.dtype, np.integer):
            raise TypeError(f"hex mesh cells must be integers, got {cells.dtype}{where}")
        if cells.min() < 0 or cells.max() >= len(pts):
            bad = int(np.nonzero((cells < 0).any(1) | (cells >= len(pts)).any(1))[0][0])
            raise ValueError(
                f"element {bad}{where} refers to node {cells[bad].tolist()}, but the mesh has "
                f"{len(pts)} nodes"
            )
        repeated = np.array([len(set(c)) < 8 for c in cells.tolist()])
        if repeated.any():
            bad = int(np.nonzero(repeated)[0][0])
            raise ValueError(
                f"element {bad}{where} repeats a node ({cells[bad].tolist()}): a collapsed "
                f"hexahedron has zero volume; {int(repeated.sum())} such element(s)"
            )
        object.__setattr__(self, "points", np.ascontiguousarray(pts))
        object.__setattr__(self, "cells", np.ascontiguousarray(cells, dtype=np.int64))
        if self.porosity is not None:
            p = np.asarray(self.porosity, dtype=np.float64).reshape(-1)
            if len(p) != len(cells):
                raise ValueError(
                    f"{len(p)} porosity values for {len(cells)} elements{where}: give one per "
                    "element"
                )
            bad = ~((p > 0) & (p < 1))
            if bad.any():
                i = int(np.nonzero(bad)[0][0])
                raise ValueError(
                    f"element {i}{where} has porosity target {p[i]!r}; a void fraction "
                    "between 0 and 1 is needed"
                )
            object.__setattr__(self, "porosity", p)

    @property
    def n_elements(self) -> int:
        """Number of elements."""
        return len(self.cells)

    @property
    def corners(self) -> np.ndarray:
        """(E, 8, 3) float64 [mm] corner positions."""
        return self.points[self.cells]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) (3,) float64 [mm] of the nodes used by elements."""
        c = self.corners.reshape(-1, 3)
        return c.min(axis=0), c.max(axis=0)

    def with_porosity(self, porosity) -> HexMesh:
        """The same mesh with per-element targets ``porosity`` (a number or (E,) array)."""
        p = np.asarray(porosity, dtype=np.float64).reshape(-1)
        if p.size == 1:
            p = np.full(self.n_elements, float(p[0]))
        return HexMesh(points=self.points, cells=self.cells, porosity=p, source=self.source)


# --- geometry in NumPy (small per-element work) -----------------------------------------------


def shape_functions(xi: np.ndarray) -> np.ndarray:
    """Trilinear shape functions (eq. 13).

    Parameters
    ----------
    xi : (n, 3) float
        Natural coordinates.

    Returns
    -------
    (n, 8) float64
    """
    xi = np.asarray(xi, dtype=np.float64)
    return np.prod(1.0 + CORNER_SIGNS[None] * xi[:, None, :], axis=2) / 8.0


def map_points(mesh: HexMesh, xi: np.ndarray) -> np.ndarray:
    """Forward map of natural points ``xi`` (n, 3) in every element: (E, n, 3) float64 [mm]."""
    return np.einsum("ni,eij->enj", shape_functions(xi), mesh.corners)


def element_volumes(mesh: HexMesh) -> np.ndarray:
    """(E,) float64 [mm^3] volume of each element (2x2x2 Gauss rule: exact for trilinear maps)."""
    g = CORNER_SIGNS / math.sqrt(3.0)
    dets = _determinants(mesh, g)
    return dets.sum(axis=1)


def _determinants(mesh: HexMesh, xi: np.ndarray) -> np.ndarray:
    """(E, n) det J at natural points (NumPy; analytic derivatives of eq. 13)."""
    xi = np.asarray(xi, dtype=np.float64)
    f = 1.0 + CORNER_SIGNS[None] * xi[:, None, :]  # (n, 8, 3)
    grad = np.empty_like(f)
    grad[..., 0] = CORNER_SIGNS[None, :, 0] * f[..., 1] * f[..., 2]
    grad[..., 1] = CORNER_SIGNS[None, :, 1] * f[..., 0] * f[..., 2]
    grad[..., 2] = CORNER_SIGNS[None, :, 2] * f[..., 0] * f[..., 1]
    grad /= 8.0
    jac = np.einsum("eir,nic->enrc", mesh.corners, grad)
    return np.linalg.det(jac)


# --- element checks ------------------------------------------------------------------------------


def element_quality(mesh: HexMesh, *, device: str = "cpu") -> np.ndarray:
    """Per element ``[min det J, max det J, min scaled Jacobian]`` over corners, Gauss points and
    centre (Warp kernel :func:`kernels.hexmap.element_quality`).

    Returns
    -------
    (E, 3) float64 (det J in mm^3; the scaled Jacobian is 1 for a cube, <= 0 when inverted)
    """
    from kernels.hexmap import element_quality as kernel
    from scaffold.runtime.device import resolve_device, warp

    wp = warp()
    dev = resolve_device(device)
    verts, cells = _warp_mesh(mesh, dev)
    out = wp.empty((mesh.n_elements, 3), dtype=float, device=dev)
    wp.launch(kernel, dim=mesh.n_elements, inputs=[verts, cells], outputs=[out], device=dev)
    return out.numpy().astype(np.float64)


def check_elements(mesh: HexMesh, *, device: str = "cpu") -> np.ndarray:
    """Refuse inverted, tangled or degenerate elements; warn about badly distorted ones.

    Raises
    ------
    ValueError
        Naming the first element whose scaled Jacobian is below :data:`MIN_SCALED_JACOBIAN`
        anywhere (corners, Gauss points, centre), or whose det J relative to its size is below
        :data:`MIN_RELATIVE_DET`, its figures, and how many such elements there are.

    Returns
    -------
    quality : (E, 3) float64
        As :func:`element_quality`.
    """
    q = element_quality(mesh, device=device)
    where = f" of {mesh.source}" if mesh.source else ""
    c = mesh.corners
    longest = np.linalg.norm(c[:, EDGES[:, 0]] - c[:, EDGES[:, 1]], axis=2).max(axis=1)
    relative = q[:, 0] / np.maximum((longest / 2) ** 3, 1e-300)
    bad = np.nonzero(~((q[:, 2] > MIN_SCALED_JACOBIAN) & (relative > MIN_RELATIVE_DET)))[0]
    if len(bad):
        i = int(bad[0])
        what = "inverted or tangled" if q[i, 0] <= 0 else "degenerate (nearly flat)"
        raise ValueError(
            f"element {i}{where} is {what}: its Jacobian determinant reaches {q[i, 0]:.3g} mm^3 "
            f"(scaled Jacobian {q[i, 2]:.3g}, relative {relative[i]:.2g}; at least "
            f"{MIN_SCALED_JACOBIAN:g} and {MIN_RELATIVE_DET:g} are needed everywhere in an "
            f"element); {len(bad)} bad element(s): "
            f"{', '.join(str(int(b)) for b in bad[:10])}{' ...' if len(bad) > 10 else ''}"
        )
    poor = np.nonzero(q[:, 2] < WARN_SCALED_JACOBIAN)[0]
    if len(poor):
        worst = int(poor[np.argmin(q[poor, 2])])
        warnings.warn(
            f"{len(poor)} badly distorted element(s){where} (scaled Jacobian below "
            f"{WARN_SCALED_JACOBIAN:g}); worst is element {worst} at {q[worst, 2]:.3f}: cells "
            "there are strongly sheared",
            stacklevel=2,
        )
    return q


def _face_keys(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(E*6, 4) sorted node tuples of all faces, and the (E*6, 4) ordered ones."""
    ordered = cells[:, FACE_CORNERS].reshape(-1, 4)
    return np.sort(ordered, axis=1), ordered


def boundary_faces(mesh: HexMesh) -> np.ndarray:
    """(E, 6) int32: 1 where the element's face (``2 * axis + side``) is on the mesh's outside."""
    keys, _ = _face_keys(mesh.cells)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return (counts[inverse.reshape(-1)] == 1).astype(np.int32).reshape(-1, 6)


def face_orientation_mismatches(mesh: HexMesh) -> np.ndarray:
    """Shared faces whose two elements parametrise them differently.

    Returns
    -------
    (M, 2) int64
        Element pairs; empty when every shared face has the same natural axis (opposite sides)
        and the same tangential corner order on both sides, which is what makes the mapped TPMS
        continuous across it.
    """
    keys, ordered = _face_keys(mesh.cells)
    face_id = np.tile(np.arange(6), mesh.n_elements)
    elem = np.repeat(np.arange(mesh.n_elements), 6)
    order = np.lexsort(keys.T[::-1])
    k = keys[order]
    same = np.all(k[1:] == k[:-1], axis=1)
    a, b = order[:-1][same], order[1:][same]
    axis_ok = (face_id[a] // 2 == face_id[b] // 2) & (face_id[a] != face_id[b])
    order_ok = np.all(ordered[a] == ordered[b], axis=1)
    bad = ~(axis_ok & order_ok)
    return np.stack([elem[a][bad], elem[b][bad]], axis=1)


# --- built-in meshes -----------------------------------------------------------------------------


def structured_lattice(
    size: tuple[float, float, float],
    cells: tuple[int, int, int],
    *,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> HexMesh:
    """A regular lattice of ``cells`` (nx, ny, nz) hexahedra filling a box.

    Parameters
    ----------
    size : (3,) float [mm]
        Box edges x, y, z.
    cells : (3,) int
        Elements along x, y, z.
    origin : (3,) float [mm]
        Lower corner.
    """
    n = tuple(int(c) for c in cells)
    if len(n) != 3 or min(n) < 1:
        raise ValueError(f"a lattice needs at least one element per axis (x y z), got {cells}")
    if any(not (s > 0) for s in size):
        raise ValueError(f"lattice size must be positive, got {size} mm")
    axes = [np.linspace(o, o + s, k + 1) for o, s, k in zip(origin, size, n, strict=True)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    nx, ny, nz = n

    def node(ix, iy, iz):
        return ix + (nx + 1) * (iy + (ny + 1) * iz)

    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    ix, iy, iz = ix.ravel(), iy.ravel(), iz.ravel()
    conn = np.stack(
        [
            node(ix + dx, iy + dy, iz + dz)
            for dx, dy, dz in ((CORNER_SIGNS + 1) // 2).astype(int).tolist()
        ],
        axis=1,
    )
    return HexMesh(
        points=points,
        cells=conn,
        source=f"lattice {nx}x{ny}x{nz} over {' x '.join(f'{s:g}' for s in size)} mm",
    )


def box_face_constraints(mesh: HexMesh, *, tol: float = 1e-9) -> np.ndarray:
    """(V, 3) bool: coordinates held fixed so nodes on the box's faces stay on them."""
    lo, hi = mesh.bounds
    span = np.maximum(hi - lo, 1e-12)
    p = mesh.points
    return (np.abs(p - lo) <= tol * span) | (np.abs(p - hi) <= tol * span)


def boundary_nodes(mesh: HexMesh) -> np.ndarray:
    """(V,) bool: nodes on the mesh's outside faces."""
    faces = boundary_faces(mesh).astype(bool)
    on = np.zeros(len(mesh.points), dtype=bool)
    e, f = np.nonzero(faces)
    on[mesh.cells[e[:, None], FACE_CORNERS[f]].ravel()] = True
    return on


def adapt_to_size(
    mesh: HexMesh,
    size: Callable[[np.ndarray], np.ndarray],
    *,
    fixed: np.ndarray | None = None,
    iterations: int = 300,
    relax: float = 0.6,
    device: str = "cpu",
) -> HexMesh:
    """Move inner vertices so that the local element size follows ``size`` (boundary kept).

    Each element edge is a spring of stiffness ``1 / size(midpoint)``; the free node coordinates
    are relaxed (weighted Jacobi) to the springs' equilibrium, where in 1-D the spacing is exactly
    proportional to ``size`` (equidistribution) and in 3-D it follows it closely. Nodes on the
    boundary keep their position (or, through ``fixed``, only the coordinates that hold them on
    the boundary, e.g. :func:`box_face_constraints`). If the result would have an element below
    :data:`MIN_SCALED_JACOBIAN`, the displacement is halved until none is.

    Parameters
    ----------
    mesh : HexMesh
    size : callable (n, 3) [mm] -> (n,) [mm]
        Wanted local cell size (only ratios matter: the element count is the mesh's).
    fixed : (V, 3) bool, optional
        Coordinates that may not move; default: all three of every boundary node.
    iterations, relax :
        Jacobi sweeps and under-relaxation factor in (0, 1].

    Returns
    -------
    HexMesh
        Same connectivity and targets, moved points.
    """
    if fixed is None:
        fixed = np.repeat(boundary_nodes(mesh)[:, None], 3, axis=1)
    fixed = np.asarray(fixed, dtype=bool)
    if fixed.shape != mesh.points.shape:
        raise ValueError(f"fixed must be (V, 3) bool like the points, got {fixed.shape}")
    if not 0 < relax <= 1:
        raise ValueError(f"relax must be in (0, 1], got {relax}")
    edges = np.unique(np.sort(mesh.cells[:, EDGES].reshape(-1, 2), axis=1), axis=0)
    a, b = edges[:, 0], edges[:, 1]
    nv = len(mesh.points)
    start = mesh.points.copy()
    p = start.copy()
    free = ~fixed
    for _ in range(int(iterations)):
        s = np.asarray(size(0.5 * (p[a] + p[b])), dtype=np.float64)
        if s.shape != (len(a),) or not np.all(s > 0):
            raise ValueError("the size field must give one positive size (mm) per point")
        k = 1.0 / s
        wsum = np.bincount(a, k, nv) + np.bincount(b, k, nv)
        target = np.empty_like(p)
        for c in range(3):
            target[:, c] = (np.bincount(a, k * p[b, c], nv) + np.bincount(b, k * p[a, c], nv)) / (
                wsum
            )
        p = np.where(free, (1 - relax) * p + relax * target, p)
    for _ in range(12):
        moved = HexMesh(points=p, cells=mesh.cells, porosity=mesh.porosity, source=mesh.source)
        if element_quality(moved, device=device)[:, 2].min() > MIN_SCALED_JACOBIAN:
            return moved
        p = 0.5 * (p + start)
    warnings.warn(
        "moving the nodes by the size field folds elements however far it is scaled back; the "
        "mesh is left as it was",
        stacklevel=2,
    )
    return mesh


def _warp_mesh(mesh: HexMesh, device: str):
    from scaffold.runtime.device import warp

    wp = warp()
    verts = wp.array(mesh.points.astype(np.float32), dtype=wp.vec3, device=device)
    cells = wp.array(mesh.cells.astype(np.int32), dtype=wp.int32, device=device)
    return verts, cells
