"""Local thickness brick by brick, exact across brick seams (Tb.Th, Tb.Sp, pore sizes).

The definition is :func:`scaffold.imaging.morphometry.local_thickness`'s (Hildebrand &
Ruegsegger, spheres centred on voxel centres, radius = Euclidean distance to the nearest
other-phase voxel centre in the ROI). A volume that does not fit at once takes two passes
over z-bricks:

1. **ridge** (:func:`ridge_brick`): the distance ``D`` and the distance ridge of each core. A
   slab's distance is exact at a voxel when it is no larger than the voxel's distance to the
   slab's cut ends (the true nearest voxel cannot lie beyond them); the ridge test of a core
   voxel reads ``D`` up to ``RIDGE_HOOD`` slices away, so the slab's halo grows until those
   rows are exact. Distances are computed on those rows alone: the halo's slices are only
   read (their other-phase voxels count in the transform's pass along z). The ridge spheres
   (centre and radius, 8 bytes each) are kept;
2. **paint** (:func:`paint_brick`): every sphere centred within ``P = floor(R / h_z) + 1``
   slices of a core (``R`` the largest radius: a sphere reaches no further) is painted onto
   that core, largest first. No distances and no halo are needed.

So the map of every core voxel equals the whole-volume map bit for bit: the same distances, the
same ridge, and painting takes a maximum, which does not depend on order. Statistics are made
from a table of (value, count) pairs summed over bricks (:class:`ValueCounts`), so means,
percentiles and histograms are the whole volume's too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scaffold.imaging.morphometry import ValueCounts
from scaffold.runtime.device import resolve_device, warp

THICKNESS_BYTES_PER_VOXEL = 24
"""Host memory of the one-go thickness of a whole volume per voxel: masks, the distances
(float32) and their ridge, the radius map and the thickness."""

PAINT_ON_DEVICE = True
"""On CUDA, paint the spheres on the GPU (one launch per distinct radius, largest first, the
spheres of a radius in parallel) rather than with the CPU's sorted painter; both give the same
map."""

FIRST_HALO = 16
"""Slices of halo the first distance pass starts with (doubled where a core is not exact)."""


def distance_to_other(other: np.ndarray, voxel_size_mm, *, device="cpu", rows=None) -> np.ndarray:
    """Euclidean distance [mm] (float32, exact; Warp kernels on ``device``) from each voxel
    centre to the nearest ``other`` voxel centre; +inf everywhere when ``other`` is empty.
    ``rows``: only those planes (every plane's ``other`` voxels counted)."""
    from scaffold.imaging.distance import distance_transform

    return distance_transform(other, voxel_size_mm, device=device, rows=rows)


def exact_rows(dist: np.ndarray, z0: int, a: int, b: int, nz: int, hz: float) -> np.ndarray:
    """Per voxel of planes ``z0 .. z0 + len(dist)``, whose distances were computed from the
    other phase of slab ``[a, b)``: whether its distance is certainly the whole volume's.

    True where ``dist`` is no more than the distance to the slab's cut ends (a slab end on the
    volume's boundary is no cut).
    """
    z = np.arange(z0, z0 + len(dist), dtype=np.float64)
    lo = (z - a) * hz if a > 0 else np.full(z.shape, np.inf)
    hi = (b - 1 - z) * hz if b < nz else np.full(z.shape, np.inf)
    return dist <= np.minimum(lo, hi)[:, None, None]


@dataclass
class PhaseSlab:
    """Target (phase in the ROI) and other-phase voxels of a slab."""

    target: np.ndarray
    other: np.ndarray


def _phase_slab(inp, a: int, b: int, phase: str) -> PhaseSlab:
    mask, roi = inp.bone(a, b)
    bone = mask & roi
    pores = ~mask & roi
    return PhaseSlab(bone, pores) if phase == "bone" else PhaseSlab(pores, bone)


RIDGE_BYTES_PER_VOXEL = 16
"""Host memory of the ridge pass per voxel of the rows whose distances it computes (the core
and the ridge test's reach): the distances (float32) with the transform's own buffers, the
ridge flags, the exactness flags and their temporaries; plus :data:`READ_BYTES_PER_VOXEL`."""

READ_BYTES_PER_VOXEL = 8
"""Host memory of the ridge pass per voxel of the slab it reads (halo included): the slab as
read, its segmentation, ROI and the two phase masks."""

PAINT_BYTES_PER_VOXEL = 16
"""Host memory of the paint pass per core voxel: the slab as read, its segmentation and target
mask, the radius map (float32), and the target's radii with their sorted table (measured: about
15 bytes at a 70 % phase, the process's own ~0.2 GB aside)."""

CENTRE_BYTES = 8
"""Host memory of one ridge sphere between the passes: its in-slice index (uint32) and its
radius (float32); the slice is implied by the per-slice counts."""

PAINT_BYTES_PER_SPHERE = 48
"""Host memory of one sphere a paint brick paints: its centre (3 int32) and radius, sorted by
radius, the sort's order, and the per-slab copies the painter's threads take."""


@dataclass
class RidgePart:
    """Pass 1 of a brick (:func:`ridge_brick`): the ridge spheres centred in its core."""

    z0: int
    counts: np.ndarray  # (core slices,) int64: spheres centred in each core slice
    yx: np.ndarray  # (n,) uint32: y * X + x of each centre, by slice then row
    radii: np.ndarray  # (n,) float32 [mm]
    max_radius_mm: float  # largest distance over the core's phase voxels (0 when none)
    halo: int  # slices of halo that made the core's distances exact
    any_other: bool


def ridge_brick(brick, *, inp, phase: str, first_halo: int = FIRST_HALO) -> RidgePart:
    """Exact distances and the distance ridge of the core's ``phase`` voxels (pass 1).

    The distance of a slab can only be too large where the nearest other-phase voxel lies
    beyond its cut ends, so the ridge test of a core voxel, which reads distances up to
    :data:`~scaffold.imaging.morphometry.RIDGE_HOOD` slices away, is the whole volume's once
    those rows are exact (:func:`exact_rows`). The slab starts with ``first_halo`` slices each
    side; where a row is not exact, the halo doubles, or grows at once to what the slab's own
    (too large) distances show is enough when that is less.
    """
    from scaffold.imaging import morphometry as morph

    wp = warp()
    dev = resolve_device(inp.device)
    vol = inp.volume
    nz, ny, nx = vol.shape
    vox = vol.voxel_size_mm
    hood = morph.RIDGE_HOOD
    halo = max(1, int(first_halo))
    n_core = brick.z1 - brick.z0
    while True:
        a, b = brick.reach(halo + hood, nz)
        s = _phase_slab(inp, a, b, phase)
        c0, c1 = brick.z0 - a, brick.z1 - a
        r0, r1 = max(0, c0 - hood), min(b - a, c1 + hood)  # rows the ridge test reads
        any_other = bool(s.other.any())
        if not s.target[c0:c1].any():
            empty = np.zeros(0, np.uint32)
            return RidgePart(brick.z0, np.zeros(n_core, np.int64), empty,
                             np.zeros(0, np.float32), 0.0, halo, any_other)  # fmt: skip
        # distances on the rows alone: the halo's other-phase voxels count, at a read's cost
        sub = distance_to_other(s.other, vox, device=dev, rows=(r0, r1))
        want = s.target[r0:r1]
        exact = exact_rows(sub, a + r0, a, b, nz, vox[0])
        if (a == 0 and b == nz) or (exact | ~want).all():
            break
        # slab distances only overestimate, so the largest one bounds the halo needed
        bound = float(sub[want].max())
        need = int(math.ceil(bound / vox[0])) + 1 if math.isfinite(bound) else 2 * halo
        halo = min(2 * halo, need) if need > halo else 2 * halo
    del s, exact
    sub[~want] = 0.0  # spheres are centred in the phase, inside the ROI
    radius_mm = float(sub[c0 - r0 : c1 - r0].max())
    dist_w = wp.array(sub, dtype=float, device=dev, copy=not wp.get_device(dev).is_cpu)
    ridge = morph.distance_ridge_flags(dist_w, max(radius_mm, float(sub.max())), vox).numpy()
    del dist_w
    core = ridge[c0 - r0 : c1 - r0]
    flat = np.flatnonzero(core)
    radii = sub[c0 - r0 : c1 - r0].reshape(-1)[flat].astype(np.float32)
    plane = ny * nx
    counts = np.bincount(flat // plane, minlength=n_core).astype(np.int64)
    return RidgePart(brick.z0, counts, (flat % plane).astype(np.uint32), radii, radius_mm,
                     halo, any_other)  # fmt: skip


class RidgeSpheres:
    """The ridge spheres of a whole volume, from its bricks' :class:`RidgePart` (in z order).

    Centres are kept by slice (``starts[z]`` .. ``starts[z + 1]``) as their in-slice index
    (uint32), and radii as the index of their value among the volume's distinct radii
    (``levels``, float32 [mm]; uint16 while there are fewer than 65,536 of them, as for radii
    up to about 250 cubic voxels, uint32 beyond): 6 bytes a sphere (:data:`CENTRE_BYTES` is
    the 8 of a brick's part, whose radii are floats).
    :meth:`between` gives those of a run of slices, largest first if asked (a counting sort on
    the level index, which keeps their raster order within a radius).
    """

    def __init__(self, parts, shape: tuple[int, int, int]):
        parts = sorted(parts, key=lambda p: p.z0)
        self.shape = tuple(shape)
        counts = np.zeros(shape[0], np.int64)
        for p in parts:
            counts[p.z0 : p.z0 + len(p.counts)] = p.counts
        self.starts = np.r_[0, np.cumsum(counts)]
        self.yx = np.concatenate([p.yx for p in parts]) if parts else np.zeros(0, np.uint32)
        uniques = [np.unique(p.radii) for p in parts]
        self.levels = np.unique(np.concatenate(uniques)) if parts else np.zeros(0, np.float32)
        dtype = np.uint16 if len(self.levels) < 2**16 else np.uint32
        # part by part, so the int64 indices of searchsorted never span the whole volume
        self.level = np.concatenate(
            [np.searchsorted(self.levels, p.radii).astype(dtype) for p in parts]
        ) if parts else np.zeros(0, dtype)  # fmt: skip
        self.max_radius_mm = max((p.max_radius_mm for p in parts), default=0.0)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def reach_slices(self, hz: float) -> int:
        """Slices a sphere's centre can lie from a voxel it reaches: ``floor(R / h_z) + 1``."""
        return int(math.floor(self.max_radius_mm / hz)) + 1

    @property
    def nbytes(self) -> int:
        return int(self.yx.nbytes + self.level.nbytes + self.starts.nbytes + self.levels.nbytes)

    def between(
        self, za: int, zb: int, z_origin: int = 0, *, largest_first: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Centres ``(n, 3)`` int32 (slice relative to ``z_origin``) and radii [mm] of the
        spheres centred in slices ``[za, zb)``; by decreasing radius with ``largest_first``
        (slice and raster order within a radius), else by slice."""
        za, zb = max(0, za), min(self.shape[0], zb)
        if zb <= za:
            return np.zeros((0, 3), np.int32), np.zeros(0, np.float32)
        i, j = int(self.starts[za]), int(self.starts[zb])
        nx = np.uint32(self.shape[2])
        level = self.level[i:j]
        slices = np.repeat(
            np.arange(za - z_origin, zb - z_origin, dtype=np.int32),
            np.diff(self.starts[za : zb + 1]),
        )
        yx = self.yx[i:j]
        if largest_first:
            # stable sort on the reversed level index: a radix sort for 16-bit keys
            top = level.dtype.type(len(self.levels) - 1)
            order = np.argsort(top - level, kind="stable")
            level, slices, yx = (np.take(a, order) for a in (level, slices, yx))
            del order
        centres = np.empty((j - i, 3), np.int32)  # filled column by column: no int64 copies
        centres[:, 0] = slices
        centres[:, 1] = yx // nx
        centres[:, 2] = yx % nx
        return centres, np.take(self.levels, level)


def paint_brick(
    brick, *, inp, phase: str, spheres: RidgeSpheres, shown: int | None = None,
    keep: bool = False,
) -> BrickThickness:  # fmt: skip
    """Local thickness [mm] of the core's ``phase`` voxels from the ridge spheres (pass 2).

    Every sphere that can reach the core (centred within ``floor(R / h_z) + 1`` slices, ``R``
    the largest radius) is painted onto it, largest first; the spheres come from every
    brick's pass 1, so the core's map is the whole volume's bit for bit. No distances and no
    halo are needed here.
    """
    dev = resolve_device(inp.device)
    vox = inp.volume.voxel_size_mm
    mask, roi = inp.bone(brick.z0, brick.z1)
    target_core = (mask if phase == "bone" else ~mask) & roi
    del mask, roi
    if not target_core.any():
        zero = np.zeros(target_core.shape, np.float32)
        inside = shown is not None and brick.z0 <= shown < brick.z1
        view = zero[shown - brick.z0] if inside else None
        return BrickThickness(ValueCounts.of(zero[:0]), view, 0, zero if keep else None)
    reach = spheres.reach_slices(vox[0])
    centres, radii = spheres.between(brick.z0 - reach, brick.z1 + reach, z_origin=brick.z0,
                                     largest_first=True)  # fmt: skip
    return _painted(centres, radii, target_core, brick, vox, dev, shown, keep,
                    spheres.max_radius_mm, largest_first=True)  # fmt: skip


def _painted(centres, radii, target_core, brick, vox, dev, shown, keep, radius_mm,
             largest_first=False):  # fmt: skip
    """Paint ``centres`` (core coordinates) onto ``target_core``: the brick's thickness part
    (``largest_first``: the spheres come by decreasing radius already)."""
    from scaffold.imaging import morphometry as morph

    wp = warp()
    on_device = PAINT_ON_DEVICE and not wp.get_device(dev).is_cpu
    if on_device:
        radius_w = wp.zeros(target_core.shape, dtype=float, device=dev)
    else:  # pages zeroed where the painter's threads first touch them, not here
        radius_w = wp.array(np.zeros(target_core.shape, np.float32), dtype=float, device="cpu",
                            copy=False)  # fmt: skip
    morph.paint_ridge_spheres(centres, radii, target_core, vox, radius_w,
                              largest_first=largest_first)  # fmt: skip
    radius = radius_w.numpy()  # the host array itself on the CPU; 0 off the target
    # thickness = 2 radius: doubling a float32 is exact, so the table of the radii, doubled,
    # is the table of the thickness values (no full-size thickness array)
    table = ValueCounts.of_scratch(radius[target_core])
    table.values *= np.float32(2.0)
    view = None
    if shown is not None and brick.z0 <= shown < brick.z1:
        view = np.where(target_core[shown - brick.z0], 2.0 * radius[shown - brick.z0], 0.0)
        view = view.astype(np.float32)
    thick = None
    if keep:
        thick = 2.0 * radius
        thick[~target_core] = 0.0
    return BrickThickness(table, view, len(centres), thick, radius_mm=float(radius_mm))


@dataclass
class BrickThickness:
    """A brick's local-thickness part."""

    table: ValueCounts
    shown: np.ndarray | None  # (Y, X) float32 map of the shown slice, when it is in the core
    ridge_spheres: int
    core_map: np.ndarray | None = None  # (core, Y, X) float32, when asked for
    radius_mm: float = 0.0  # the largest sphere the brick was painted for


def thickness_brick(
    brick, *, inp, phase: str, shown: int | None = None, keep: bool = False
) -> BrickThickness:
    """Local thickness [mm] of the ``phase`` voxels of a brick that is the whole volume.

    Distances, ridge and painting in one go (a volume that fits); bigger volumes take the
    two passes :func:`ridge_brick` and :func:`paint_brick`. ``keep`` returns the whole map
    too (``core_map``).
    """
    from scaffold.imaging import morphometry as morph

    wp = warp()
    dev = resolve_device(inp.device)
    vol = inp.volume
    nz = vol.shape[0]
    vox = vol.voxel_size_mm
    if (brick.z0, brick.z1) != (0, nz):
        raise ValueError("thickness_brick needs the brick to be the whole volume")
    s = _phase_slab(inp, 0, nz, phase)
    target = s.target
    if not target.any():
        zero = np.zeros(target.shape, np.float32)
        view = zero[shown] if shown is not None else None
        return BrickThickness(ValueCounts.of(zero[:0]), view, 0, zero if keep else None)
    if not s.other.any():
        raise ValueError("the region holds only one phase; local thickness needs both")
    dist = distance_to_other(s.other, vox, device=dev)
    del s
    dist[~target] = 0.0
    radius_mm = float(dist.max())  # every distance is exact; the largest is the reach
    dist_w = wp.array(dist, dtype=float, device=dev)
    ridge = morph.distance_ridge_flags(dist_w, radius_mm, vox).numpy()
    del dist_w
    centres = np.argwhere(ridge).astype(np.int32)
    del ridge
    radii = dist[tuple(centres.T)].astype(np.float32)
    del dist
    return _painted(centres, radii, target, brick, vox, dev, shown, keep, radius_mm)
