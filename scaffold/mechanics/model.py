"""Voxel models for the mechanical check: which cubes of a regular grid are solid.

A :class:`VoxelModel` is a boolean volume ``solid[z, y, x]`` of cubes of edge ``voxel`` mm, plus
the *envelope* (the part's outer shape in the same voxels) against which the relative density
and the apparent modulus are measured. Builders here take a design (lattice in a domain), one
periodic unit cell, a closed triangle mesh or an array; reading files is left to the caller.

Voxels are sampled at their centres: a voxel is solid where the design's solid function is
``<= 0`` at its centre (or, for a mesh, where the centre's winding number is above 1/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scaffold.design.specs import Domain, Grid, Lattice

POROSITY_TOLERANCE = 0.005
"""The analysis model's voxel porosity is corrected to within this of the design's target."""
MIN_VOXELS_PER_CELL = 6
"""Fewer voxels per unit cell than this cannot resolve a TPMS strut for elasticity."""
WARN_VOXELS_PER_CELL = 12
"""Below this many voxels per cell the apparent modulus can be tens of percent high
(``bench/RESULTS.md``: +30% at 10 voxels per cell on a gyroid-network block)."""
DEFAULT_VOXELS_PER_CELL = 16
"""Analysis voxel of a design when none is given: the smallest cell edge / 16."""
THIN_WARN_FRACTION = 0.2
"""Above this fraction of the solid in parts under 2 voxels across, the stiffness is not
resolved (:func:`thin_fraction`): a gyroid network at 8 voxels per cell has 31 %, at 12.5 5 %,
at 25 1 % (the voxel staircase); a sheet 1 voxel thick has all of it."""


@dataclass(frozen=True, kw_only=True, eq=False)
class VoxelModel:
    """Solid voxels of a part, for finite elements.

    Attributes
    ----------
    solid : (nz, ny, nx) bool
        Solid voxels, indexed ``[z, y, x]``.
    voxel : float [mm]
        Edge of a voxel (isotropic).
    origin : (3,) float [mm]
        Corner of voxel ``[0, 0, 0]`` (x, y, z).
    envelope : (nz, ny, nx) bool or None
        Voxels inside the part's outer shape (None: the whole box).
    periodic : bool
        True for one periodic unit cell (homogenisation); False for a finite part.
    stiffness : (nz, ny, nx) float or None
        Per-voxel multiplier of the material's moduli (a second phase, a graded material);
        positive in solid voxels. None: 1 everywhere.
    name : str
        What the model was made from (for reports).
    """

    solid: np.ndarray
    voxel: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    envelope: np.ndarray | None = None
    periodic: bool = False
    stiffness: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        solid = np.asarray(self.solid)
        if solid.ndim != 3:
            raise ValueError(f"a voxel model is a 3-D [z, y, x] volume, got shape {solid.shape}")
        if solid.dtype != np.bool_:
            if not np.isin(np.unique(solid), (0, 1)).all():
                raise ValueError(
                    f"a voxel model holds booleans (or 0/1), got values of dtype {solid.dtype}"
                )
            solid = solid.astype(bool)
        if min(solid.shape) < 1:
            raise ValueError(f"the voxel model is empty (shape {solid.shape})")
        voxel = float(self.voxel)
        if not math.isfinite(voxel) or voxel <= 0:
            raise ValueError(f"voxel size must be a positive length in mm, got {self.voxel!r}")
        if not solid.any():
            raise ValueError("the voxel model has no solid voxel")
        object.__setattr__(self, "solid", np.ascontiguousarray(solid))
        object.__setattr__(self, "voxel", voxel)
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        if self.envelope is not None:
            env = np.asarray(self.envelope, dtype=bool)
            if env.shape != solid.shape:
                raise ValueError(f"envelope shape {env.shape} differs from solid {solid.shape}")
            object.__setattr__(self, "envelope", env | solid)
        if self.stiffness is not None:
            k = np.asarray(self.stiffness, dtype=np.float64)
            if k.shape != solid.shape:
                raise ValueError(f"stiffness shape {k.shape} differs from solid {solid.shape}")
            inside = k[solid]
            if not np.isfinite(inside).all() or (inside <= 0).any():
                raise ValueError("per-voxel stiffness must be positive and finite in solid voxels")
            object.__setattr__(self, "stiffness", k)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxel counts ``(nz, ny, nx)``."""
        return tuple(self.solid.shape)

    @property
    def size_mm(self) -> tuple[float, float, float]:
        """Box edges ``(x, y, z)`` in mm."""
        nz, ny, nx = self.shape
        return (nx * self.voxel, ny * self.voxel, nz * self.voxel)

    @property
    def solid_volume_mm3(self) -> float:
        return float(self.solid.sum()) * self.voxel**3

    @property
    def envelope_volume_mm3(self) -> float:
        count = self.solid.size if self.envelope is None else int(self.envelope.sum())
        return float(count) * self.voxel**3

    @property
    def relative_density(self) -> float:
        """Solid volume over envelope volume (1 - porosity)."""
        return self.solid_volume_mm3 / self.envelope_volume_mm3


def _unit_lattice(lattice: Lattice) -> None:
    if not isinstance(lattice.porosity, float) or not isinstance(lattice.cell_size, tuple):
        raise ValueError(
            "the mechanical check builds uniform lattices only (one porosity, one cell size); "
            "export a graded design to STL and analyse the STL"
        )


def _solid_fraction(lattice, domain, grid, level, device, inside):
    from scaffold.fields.solid import solid_field

    field = solid_field(lattice, domain, grid, level=level, device=device).numpy()
    solid = (field <= 0) & inside
    return solid, 1.0 - solid.sum() / inside.sum()


def match_porosity(evaluate, level: float, slope: float, target: float):
    """The level whose voxel porosity is nearest ``target`` (bracket, then bisection).

    ``evaluate(level) -> (solid, porosity)``; porosity falls as the level rises (both kinds).
    A coarse voxel may not reach the target within :data:`POROSITY_TOLERANCE` (the porosity
    moves in steps): the nearest is returned, with a warning.
    """
    import warnings

    step = max(slope, 1e-3) * 0.05
    best = None

    def trial(lv):
        nonlocal best
        solid, p = evaluate(lv)
        if best is None or abs(p - target) < abs(best[1] - target):
            best = (solid, p)
        return p

    lo, hi = level, level
    p_lo = p_hi = trial(level)
    for _ in range(30):
        if p_lo >= target:
            break
        lo -= step
        step *= 2
        p_lo = trial(lo)
    step = max(slope, 1e-3) * 0.05
    for _ in range(30):
        if p_hi <= target:
            break
        hi += step
        step *= 2
        p_hi = trial(hi)
    for _ in range(40):
        if abs(best[1] - target) <= POROSITY_TOLERANCE / 2:
            break
        mid = 0.5 * (lo + hi)
        if trial(mid) > target:
            lo = mid
        else:
            hi = mid
    if abs(best[1] - target) > POROSITY_TOLERANCE:
        warnings.warn(
            f"the voxel model's porosity is {best[1]:.3f}, not the target {target:.3f}: the voxel "
            "is too coarse to resolve the walls finely (use a smaller --voxel)",
            stacklevel=3,
        )
    return best


def voxelize_design(
    lattice: Lattice,
    domain: Domain,
    *,
    voxel: float,
    device: str = "cpu",
    keep_islands: bool = False,
) -> VoxelModel:
    """Voxel model of a uniform lattice cut to a domain, at the lattice's target porosity.

    The level is calibrated (as :func:`scaffold.generation.generate.generate` does) and corrected
    until the model's voxel porosity is within :data:`POROSITY_TOLERANCE` of the target; solid
    pieces not face-connected to the largest are removed unless ``keep_islands``.

    Parameters
    ----------
    lattice : Lattice
        Uniform lattice (float porosity, tuple cell size).
    domain : Domain
        Outer shape, occupying ``[0, size]`` on each axis.
    voxel : float [mm]
        Analysis voxel edge; at least :data:`MIN_VOXELS_PER_CELL` per unit cell.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    keep_islands : bool

    Returns
    -------
    VoxelModel
        ``solid`` and ``envelope`` of shape ``round(size / voxel)`` per axis, ``[z, y, x]``.
    """
    from scaffold.fields.calibration import calibrate
    from scaffold.runtime.device import resolve_device

    _unit_lattice(lattice)
    voxel = _check_voxel(voxel, min(lattice.cell_size), min(domain.size))
    dev = resolve_device(device)
    n = [max(1, round(s / voxel)) for s in domain.size]  # x, y, z
    grid = Grid(origin=(voxel / 2,) * 3, voxel=voxel, shape=(n[2], n[1], n[0]))
    cal = calibrate(lattice.surface, lattice.kind, lattice.terms)
    cal.check(lattice.porosity)
    from scaffold.fields.solid import solid_field

    inside = solid_field(lattice, domain, grid, level=1e6, device=dev).numpy() <= 0
    if not inside.any():
        raise ValueError(f"no voxel centre of {voxel:g} mm lies inside the domain")
    solid, porosity = match_porosity(
        lambda level: _solid_fraction(lattice, domain, grid, level, dev, inside),
        float(cal.level_for(lattice.porosity)),
        abs(cal.slope(lattice.porosity)),
        lattice.porosity,
    )
    if not keep_islands:
        solid = largest_piece(solid)
    return VoxelModel(
        solid=solid,
        voxel=voxel,
        envelope=inside,
        name=f"{lattice.surface} {lattice.kind}, porosity {lattice.porosity:g}, "
        f"{domain.shape} {' x '.join(f'{s:g}' for s in domain.size)} mm",
    )


def voxelize_unit_cell(
    lattice: Lattice,
    *,
    voxels_per_cell: int = 16,
    device: str = "cpu",
    keep_islands: bool = False,
    shift=(0.0, 0.0, 0.0),
) -> VoxelModel:
    """One periodic unit cell of a uniform lattice at its target porosity (for homogenisation).

    The level is set so the cell's voxel porosity matches the target within
    :data:`POROSITY_TOLERANCE` (bisection on the voxel count).

    Parameters
    ----------
    lattice : Lattice
    voxels_per_cell : int
        Voxels along the smallest cell edge (others scaled to the same voxel).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    keep_islands : bool
        Keep solid pieces not connected (periodically) to the largest; removed by default.
    shift : (3,) float
        Offset of the voxel grid against the lattice, in voxels along ``x, y, z``, each in
        ``[0, 1)``. The cell is still one whole period; only where the voxel staircase cuts the
        surface changes (see :func:`scaffold.mechanics.elasticity.homogenize_lattice`).

    Returns
    -------
    VoxelModel
        ``periodic=True``, shape ``round(cell_size / voxel)`` per axis ``[z, y, x]``.
    """
    from scaffold.fields.calibration import calibrate
    from scaffold.runtime.device import resolve_device

    _unit_lattice(lattice)
    if int(voxels_per_cell) != voxels_per_cell or voxels_per_cell < MIN_VOXELS_PER_CELL:
        raise ValueError(
            f"voxels per cell must be an integer >= {MIN_VOXELS_PER_CELL}, got {voxels_per_cell!r}"
        )
    shift = tuple(float(v) for v in np.ravel(shift))
    if len(shift) != 3 or not all(0.0 <= v < 1.0 for v in shift):
        raise ValueError(f"grid shift must be 3 fractions of a voxel in [0, 1), got {shift!r}")
    dev = resolve_device(device)
    voxel = min(lattice.cell_size) / int(voxels_per_cell)
    n = [round(a / voxel) for a in lattice.cell_size]
    if any(abs(a / voxel - k) > 1e-6 for a, k in zip(lattice.cell_size, n, strict=True)):
        raise ValueError(
            f"cell size {lattice.cell_size} mm is not a whole number of {voxel:g} mm voxels "
            "on every axis; periodic homogenisation needs it"
        )
    # a box of two cells: a shifted grid's last voxel centres lie past one cell edge
    domain = Domain.box(*(2 * a for a in lattice.cell_size))
    grid = Grid(
        origin=tuple(voxel * (0.5 + v) for v in shift), voxel=voxel, shape=(n[2], n[1], n[0])
    )
    cal = calibrate(lattice.surface, lattice.kind, lattice.terms)
    cal.check(lattice.porosity)
    # Every voxel centre is inside the cell, so the domain's term never decides a voxel.
    everywhere = np.ones(grid.shape, dtype=bool)
    solid, porosity = match_porosity(
        lambda level: _solid_fraction(lattice, domain, grid, level, dev, everywhere),
        float(cal.level_for(lattice.porosity)),
        abs(cal.slope(lattice.porosity)),
        lattice.porosity,
    )
    if not keep_islands:
        solid = periodic_labels(solid) == 1
    return VoxelModel(
        solid=solid,
        voxel=voxel,
        periodic=True,
        name=f"{lattice.surface} {lattice.kind} unit cell, porosity {lattice.porosity:g}",
    )


def voxelize_mesh(vertices, faces, *, voxel: float, device: str = "cpu") -> VoxelModel:
    """Voxel model of a closed triangle mesh: voxels whose centre is inside (winding number).

    Parameters
    ----------
    vertices : (V, 3) float [mm]
    faces : (F, 3) int
    voxel : float [mm]

    Returns
    -------
    VoxelModel
        Covering the mesh's bounding box (rounded to whole voxels); the envelope is that box.
    """
    from kernels.mechanics import inside_mesh_kernel
    from scaffold.runtime.device import resolve_device, warp

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1:] != (3,) or f.ndim != 2 or f.shape[1:] != (3,) or not len(f):
        raise ValueError("the mesh is empty or not a triangle mesh")
    if not np.isfinite(v).all():
        raise ValueError("the mesh has non-finite vertex coordinates")
    lo, hi = v.min(axis=0), v.max(axis=0)
    voxel = _check_voxel(voxel, None, float((hi - lo).min()))
    n = [max(1, round(float(s) / voxel)) for s in hi - lo]  # x, y, z
    wp = warp()
    dev = resolve_device(device)
    mesh = wp.Mesh(
        points=wp.array(v - lo, dtype=wp.vec3, device=dev),
        indices=wp.array(f.astype(np.int32).ravel(), dtype=int, device=dev),
        support_winding_number=True,
    )
    inside = wp.zeros((n[2], n[1], n[0]), dtype=wp.uint8, device=dev)
    wp.launch(
        inside_mesh_kernel,
        dim=inside.shape,
        inputs=[mesh.id, wp.vec3(0.0, 0.0, 0.0), float(voxel), float(np.linalg.norm(hi - lo))],
        outputs=[inside],
        device=dev,
    )
    solid = inside.numpy().astype(bool)
    if not solid.any():
        raise ValueError(
            f"no voxel centre of {voxel:g} mm is inside the mesh; is it closed, "
            "and is --voxel smaller than its walls?"
        )
    return VoxelModel(solid=solid, voxel=voxel, origin=tuple(lo.tolist()), name="mesh")


def coarsen(model: VoxelModel, factor: int) -> VoxelModel:
    """Merge ``factor^3`` voxels into one, solid where at least half of them were.

    The volume is cropped to whole blocks.
    """
    if int(factor) != factor or factor < 1:
        raise ValueError(f"coarsening factor must be a positive integer, got {factor!r}")
    f = int(factor)
    if f == 1:
        return model
    nz, ny, nx = (s // f for s in model.shape)
    if min(nz, ny, nx) < 1:
        raise ValueError(f"coarsening by {f} leaves no voxel of a {model.shape} model")

    def blocks(a):
        a = a[: nz * f, : ny * f, : nx * f].astype(np.float32)
        return a.reshape(nz, f, ny, f, nx, f).mean(axis=(1, 3, 5))

    if model.stiffness is not None:
        raise ValueError("coarsening a model with per-voxel stiffness is not supported")
    env = None if model.envelope is None else blocks(model.envelope) >= 0.5
    return VoxelModel(
        solid=blocks(model.solid) >= 0.5,
        voxel=model.voxel * f,
        origin=model.origin,
        envelope=env,
        periodic=model.periodic,
        name=model.name,
    )


def thin_fraction(solid: np.ndarray) -> float:
    """Fraction of the solid voxels in parts under 2 voxels across.

    Those a 2 x 2 x 2 block of solid voxels cannot reach: the solid minus its morphological
    opening by that block (a strut or wall 1 voxel thick, a voxel hanging by an edge).
    """
    from scipy import ndimage

    solid = np.asarray(solid, dtype=bool)
    count = int(solid.sum())
    if count == 0:
        return 0.0
    opened = ndimage.binary_opening(solid, structure=np.ones((2, 2, 2), bool))
    return 1.0 - float(np.count_nonzero(opened & solid)) / count


def largest_piece(solid: np.ndarray) -> np.ndarray:
    """The largest face-connected piece of ``solid`` (a new array)."""
    from scipy import ndimage

    labels, n = ndimage.label(solid)
    if n <= 1:
        return solid.copy()
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def periodic_labels(solid: np.ndarray) -> np.ndarray:
    """Pieces of a periodic cell: face-connected, also across opposite faces.

    Returns
    -------
    labels : (nz, ny, nx) int64
        0 in void, ``1..P`` for the P pieces (numbered by size, largest first).
    """
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    labels, n = ndimage.label(solid)
    if n == 0:
        return labels
    pairs = [np.zeros((0, 2), dtype=np.int64)]
    for ax in range(3):
        a, b = np.take(labels, 0, axis=ax), np.take(labels, -1, axis=ax)
        both = (a > 0) & (b > 0)
        pairs.append(np.stack([a[both], b[both]], axis=1))
    pairs = np.concatenate(pairs) - 1
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, piece = connected_components(graph, directed=False)
    sizes = np.bincount(piece, weights=np.bincount(labels.ravel(), minlength=n + 1)[1:])
    rank = np.empty(len(sizes), dtype=np.int64)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(1, len(sizes) + 1)
    table = np.concatenate([[0], rank[piece]])
    return table[labels]


def _check_voxel(voxel, cell: float | None, smallest_edge: float) -> float:
    try:
        voxel = float(voxel)
    except (TypeError, ValueError):
        raise ValueError(f"voxel must be a length in mm, got {voxel!r}") from None
    if not math.isfinite(voxel) or voxel <= 0:
        raise ValueError(f"voxel must be a positive length in mm, got {voxel!r}")
    if cell is not None and cell / voxel < MIN_VOXELS_PER_CELL:
        raise ValueError(
            f"voxel {voxel:g} mm gives {cell / voxel:.1f} voxels per {cell:g} mm cell; "
            f"at least {MIN_VOXELS_PER_CELL} are needed (use --voxel "
            f"{cell / MIN_VOXELS_PER_CELL:g} or smaller)"
        )
    if cell is not None and cell / voxel < WARN_VOXELS_PER_CELL:
        import warnings

        warnings.warn(
            f"{cell / voxel:.1f} voxels per cell: the modulus may be tens of percent high "
            f"({WARN_VOXELS_PER_CELL}+ recommended, --voxel {cell / WARN_VOXELS_PER_CELL:g})",
            stacklevel=3,
        )
    if voxel > smallest_edge / 2:
        raise ValueError(
            f"voxel {voxel:g} mm is too coarse for a part whose smallest edge is "
            f"{smallest_edge:g} mm (at most {smallest_edge / 2:g} mm)"
        )
    return voxel
