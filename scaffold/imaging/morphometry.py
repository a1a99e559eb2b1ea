"""Trabecular morphometry of a segmented volume (direct 3-D methods; lengths in mm).

Names follow Bouxsein et al. 2010 (J Bone Miner Res 25:1468): BV/TV, Tb.Th, Tb.Sp, Tb.N, BS/BV,
Conn.D; plus the seed's MTPT, TBV and TN (Shi et al. 2018, section II-A). Every function takes
the bone mask (True = bone) indexed ``[z, y, x]``, the voxel size ``(z, y, x)`` in mm, and an
optional region of interest (``roi``, True = analysed); outside the ROI is neither bone nor pore.

Conventions, stated once:

* **Local thickness** (Hildebrand & Ruegsegger 1997): at each voxel of a phase, the diameter of
  the largest sphere that contains the voxel and fits in the phase. A sphere centred on voxel
  ``c`` has radius ``D(c)``, the Euclidean distance from ``c`` to the nearest voxel centre of the
  other phase inside the ROI; it holds the voxels with ``|x - c| < D(c)``. The edge of the volume
  (or of the ROI) is not a boundary of the phase -- a cut is not a surface, as in BoneJ -- so a
  trabecula or pore cut by the edge is not measured thinner than it is. A plate ``t`` voxels
  thick measures ``t`` for even ``t`` and ``t + 1`` for odd ``t`` (its centre voxel lies a whole
  ``(t + 1) / 2`` voxels from the pore voxels on both sides): the odd-t voxel effect, one voxel
  at most, shared with BoneJ and ImageJ's Local Thickness.
  Tb.Th is the mean over bone voxels, Tb.Sp the mean over pore voxels.
* **Tb.N** = 1 / (Tb.Th + Tb.Sp) (the direct, model-free definition; plate model would be
  BV/TV / Tb.Th).
* **BS** is the area of the marching-cubes surface (level 0.5) between bone and pore inside the
  ROI; the faces where the ROI cuts through bone are not bone surface. For BS/BV the bone volume
  is measured over the same region (the cells the surface is computed on), so a plate ``t``
  voxels thick gives exactly 2/t.
* **Euler characteristic** of the bone, 26-connected (background 6-connected), whole ROI;
  **Conn.D** = (1 - chi) / TV, with no edge correction.
* **DA** (degree of anisotropy) from the mean intercept length: intercepts of the bone/pore
  interface along the 13 lattice directions, a fabric tensor ``M`` fitted to
  ``1 / MIL(n)^2 = n^T M n``; ``da = 1 - lambda_min / lambda_max`` (0 isotropic, 1 all
  interfaces parallel; BoneJ's convention), ``da_mil_ratio = MIL_max / MIL_min``.
* **MTPT** = S / C per slice (eq. 2 of Shi et al.): bone area over bone perimeter (inner and
  outer boundaries), the perimeter by the Crofton formula (see :func:`slice_perimeter`).
* **TBV** = bone volume / total volume of the region (the fraction Shi et al. describe; their
  eq. 3 writes it as V1 / V2).
* **TN** = number of 8-connected bone regions in each slice, with their centroids.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from scaffold.imaging.volume import voxel_triple
from scaffold.runtime.device import resolve_device, split_launch, warp

LATTICE_DIRECTIONS = tuple(
    d
    for d in itertools.product((-1, 0, 1), repeat=3)
    if d > (0, 0, 0) and any(d)  # one of each +- pair: 13 directions
)
"""The 13 directions ``(dz, dy, dx)`` of the 3x3x3 neighbourhood, one of each opposite pair."""


def _prepare(mask, voxel_size_mm, roi):
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim == 2:
        mask = mask[np.newaxis]
    if mask.ndim != 3:
        raise ValueError(f"expected a [z, y, x] mask, got shape {mask.shape}")
    vox = voxel_triple(voxel_size_mm)
    if roi is None:
        roi = np.ones(mask.shape, dtype=bool)
    else:
        roi = np.asarray(roi, dtype=bool).reshape(mask.shape) if np.size(roi) == mask.size else roi
        if roi.shape != mask.shape:
            raise ValueError(f"ROI shape {np.shape(roi)} does not match the mask {mask.shape}")
    return mask, vox, roi


def require_3d(mask, measure: str) -> None:
    """Raise ``ValueError`` if ``mask`` is a single slice (``measure`` needs 3-D)."""
    if np.ndim(mask) == 2 or np.shape(mask)[0] < 2:
        raise ValueError(f"{measure} needs a 3-D volume (at least 2 slices); got one 2-D image")


def bone_volume_fraction(mask, *, roi=None) -> float:
    """BV/TV: bone voxels / ROI voxels."""
    mask, _, roi = _prepare(mask, 1.0, roi)
    tv = int(np.count_nonzero(roi))
    if tv == 0:
        raise ValueError("the region of interest is empty")
    return float(np.count_nonzero(mask & roi)) / tv


# --- local thickness -------------------------------------------------------------------------


RIDGE_HOOD = 2
"""Neighbourhood (voxels each way) searched for a containing sphere by the ridge kernel."""

PAINT_BLOCK = 4
"""Edge (voxels) of the CPU sphere painter's blocks: 4^3 voxels, one ``uint64`` bit mask each
(``kernels.imaging.PAINT_BLOCK``)."""

PAINT_THREADS = 64
"""Most CPU threads (z-slabs) the sphere painter and the ridge kernel use (one per core, up to
this many)."""


def ball_reach_table(
    radius_mm: float, voxel_size_mm, hood: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Lookup table of the distance-ridge kernel (see :func:`kernels.imaging.distance_ridge`).

    Returns
    -------
    keys : (K,) float32 [mm^2]
        Distinct squared lengths ``|v|^2`` of lattice offsets ``v`` up to ``radius_mm``.
    reach : (K, (hood + 1)^3 - 1) float32 [mm^2]
        ``max (|v|^2 - 2 v . o)`` over offsets with ``|v|^2 <= keys[j]``, for the neighbour
        offsets ``o = (a, b, c)`` in {0 .. hood}^3 (column ``(a w + b) w + c - 1``, ``w = hood +
        1``), scaled by the voxel size. Only offsets ``v`` with all components <= 0 are needed
        (they maximise the expression for ``o >= 0``; the ball is symmetric).
    """
    vox = np.asarray(voxel_triple(voxel_size_mm), dtype=np.float64)
    n = np.floor(radius_mm / vox).astype(int) + 1
    g = [-np.arange(m + 1, dtype=np.float64) * h for m, h in zip(n, vox, strict=True)]
    vz, vy, vx = (a.ravel() for a in np.meshgrid(*g, indexing="ij"))
    key = vz * vz + vy * vy + vx * vx
    order = np.argsort(key, kind="stable")
    key, vz, vy, vx = key[order], vz[order], vy[order], vx[order]
    last = np.r_[np.nonzero(np.diff(key))[0], key.size - 1]
    # Keep the keys whose whole ball lies in the enumerated box (n voxels along each axis).
    last = last[key[last] <= float(np.min(n * vox)) ** 2]
    cols = []
    for a, b, c in itertools.product(range(hood + 1), repeat=3):
        if a or b or c:
            val = key - 2.0 * (vz * (a * vox[0]) + vy * (b * vox[1]) + vx * (c * vox[2]))
            cols.append(np.maximum.accumulate(val)[last])
    return key[last].astype(np.float32), np.stack(cols, axis=1).astype(np.float32)


def distance_ridge_flags(dist_w, radius_mm: float, voxel_size_mm, *, hood: int = RIDGE_HOOD):
    """The distance ridge (``uint8`` Warp array on ``dist_w``'s device) of a distance map.

    See :func:`kernels.imaging.distance_ridge`; ``radius_mm`` bounds the distances (it sizes
    the lookup table). On the CPU the planes are split into z-slabs, one thread each.
    """
    from kernels.imaging import distance_ridge

    wp = warp()
    dev = dist_w.device
    vox = voxel_triple(voxel_size_mm)
    keys, reach = ball_reach_table(float(radius_mm), vox, hood)
    ridge_w = wp.empty(dist_w.shape, dtype=wp.uint8, device=dev)
    head = [dist_w, wp.vec3(*vox), wp.array(keys, dtype=float, device=dev),
            wp.array(reach, dtype=float, device=dev), hood]  # fmt: skip
    nz, ny, nx = dist_w.shape

    def run(z0, z1):
        wp.launch(distance_ridge, dim=(z1 - z0, ny, nx), inputs=[*head, z0], outputs=[ridge_w],
                  device=dev)  # fmt: skip

    split_launch(run, nz, distance_ridge, str(dev), most=PAINT_THREADS)
    return ridge_w


def local_thickness(phase, voxel_size_mm, *, roi=None, device="cpu") -> np.ndarray:
    """Local thickness map of a phase (Hildebrand & Ruegsegger), as a diameter.

    Parameters
    ----------
    phase : (Z, Y, X) bool
        The phase to measure (bone for Tb.Th, pores for Tb.Sp).
    voxel_size_mm : float or (3,) float [mm]
        ``(z, y, x)``; anisotropic voxels are handled exactly (ellipsoids in index space).
    roi : (Z, Y, X) bool, optional
        Only the other phase's voxels inside the ROI bound the spheres.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
        Where the sphere kernels run.

    Returns
    -------
    thickness : (Z, Y, X) float32 [mm]
        Diameter of the largest inscribed sphere containing each phase voxel; 0 elsewhere.

    Notes
    -----
    The exact Euclidean distance transform (:mod:`scaffold.imaging.distance`, Warp kernels)
    gives each voxel's sphere; spheres contained in a
    neighbour's sphere (as voxel sets) are dropped -- they change no maximum -- leaving the
    distance ridge. On a GPU a Warp kernel paints the ridge spheres in parallel with an atomic
    maximum; on the CPU (one thread) they are painted largest first and each voxel only once,
    skipping finished blocks and rows (``kernels.imaging.paint_spheres_sorted``). Both equal the
    maximum over every voxel's own sphere, the brute-force definition.
    """
    from scaffold.imaging.distance import distance_transform

    phase, vox, roi = _prepare(phase, voxel_size_mm, roi)
    wp = warp()
    dev = resolve_device(device)
    target = phase & roi
    if not target.any():
        return np.zeros(phase.shape, dtype=np.float32)
    other = ~phase & roi
    if not other.any():
        raise ValueError("the region holds only one phase; local thickness needs both")
    dist = distance_transform(other, vox, device=dev)
    del other
    dist[~target] = 0.0  # spheres are centred in the phase, inside the ROI
    dist_w = wp.array(dist, dtype=float, device=dev)
    ridge_w = distance_ridge_flags(dist_w, float(dist.max()), vox)
    ridge = ridge_w.numpy()
    del ridge_w
    centres = np.argwhere(ridge).astype(np.int32)
    del ridge
    dist = dist_w.numpy()
    radii = dist[tuple(centres.T)].astype(np.float32)
    del dist
    dist_w.zero_()  # reuse as the radius map
    paint_ridge_spheres(centres, radii, target, vox, dist_w)
    radius = dist_w.numpy()
    radius[~target] = 0.0
    return 2.0 * radius


def paint_ridge_spheres(
    centres, radii, target, voxel_size_mm, radius_map, *, largest_first: bool = False
) -> None:
    """Paint spheres into ``radius_map`` (zeros, float32 Warp array) on its device: on the
    ``target`` voxels, the largest radius of the spheres holding each voxel (0 elsewhere).

    Largest sphere first, each voxel painted once: on the CPU one sequential kernel per z-slab
    thread (:func:`_paint_sorted_cpu`), on CUDA one launch per distinct radius, its spheres in
    parallel (:func:`_paint_levels`). Both skip the 4^3 blocks with nothing left to paint.
    ``largest_first``: the spheres already come by decreasing radius (not sorted again).
    """
    vox = voxel_triple(voxel_size_mm)
    if not largest_first:
        centres, radii = _largest_first(centres, radii)
    if radius_map.device.is_cpu:
        _paint_sorted_cpu(centres, radii, target, vox, radius_map)
    else:
        _paint_levels(centres, radii, target, vox, radius_map)


def _paint_levels(centres, radii, target, vox, radius_map) -> None:
    """Spheres sorted by decreasing radius painted on ``radius_map``'s device, one launch per
    distinct radius (:func:`kernels.imaging.paint_spheres_level`); spheres of one radius paint
    in parallel."""
    from kernels.imaging import paint_spheres_level

    wp = warp()
    dev = radius_map.device
    if not len(radii):
        return
    starts = np.r_[0, np.nonzero(np.diff(radii))[0] + 1, len(radii)]
    free_w = _free_bits(target, dev)
    centres_w = wp.array(centres, dtype=wp.vec3i, device=dev)
    spacing = wp.vec3(*vox)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        # block planes a sphere spans in z (one spare: the kernel rounds in float32)
        planes = int(math.floor(float(radii[a]) / vox[0])) * 2 // PAINT_BLOCK + 3
        wp.launch(
            paint_spheres_level,
            dim=(int(b - a), planes),
            inputs=[centres_w[int(a) : int(b)], float(radii[a]), spacing, free_w],
            outputs=[radius_map],
            device=dev,
        )


def _largest_first(centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The spheres sorted by decreasing radius, those of one radius in their given (raster)
    order: spheres of equal radius paint the same value, so any order gives the same map, but
    neighbours painted one after the other keep the painter's memory walk local (an unstable
    sort made the painting 10 % slower). ``np.take`` gathers the (n, 3) rows about three times
    faster than fancy indexing."""
    order = np.argsort(-radii, kind="stable")
    return np.take(centres, order, axis=0), np.take(radii, order)


def _free_bits(target: np.ndarray, device):
    """One ``uint64`` bit mask per 4^3 block of the ``target`` voxels (still to paint), a Warp
    array on ``device`` (:func:`kernels.imaging.pack_blocks`)."""
    from kernels.imaging import pack_blocks

    wp = warp()
    blocks = tuple(-(-n // PAINT_BLOCK) for n in target.shape)
    free_w = wp.empty(blocks, dtype=wp.uint64, device=device)
    mask = np.ascontiguousarray(target).view(np.uint8)
    on_cpu = wp.get_device(device).is_cpu
    mask_w = wp.array(mask, dtype=wp.uint8, device=device, copy=not on_cpu)  # no host copy

    def run(z0, z1):
        wp.launch(pack_blocks, dim=(z1 - z0, *blocks[1:]), inputs=[mask_w, z0], outputs=[free_w],
                  device=device)  # fmt: skip

    split_launch(run, blocks[0], pack_blocks, str(device), most=PAINT_THREADS)
    return free_w


def paint_free_blocks(target: np.ndarray):
    """The sorted painter's bookkeeping for ``target`` (host Warp arrays): the block bit masks
    (:func:`_free_bits`) and the block rows' links over empty blocks (see
    :func:`kernels.imaging.paint_spheres_sorted`)."""
    wp = warp()
    free_w = _free_bits(target, "cpu")
    bz, by, bx = free_w.shape
    links = np.empty((bz, by, bx + 1), dtype=np.int32)
    links[...] = np.arange(bx + 1, dtype=np.int32)
    links[:, :, :-1][free_w.numpy() == 0] += 1  # nothing to paint: skip the block
    return free_w, wp.array(links, dtype=wp.int32, device="cpu")


def _paint_sorted_cpu(centres, radii, target, vox, radius_map) -> None:
    """Largest-first sphere painting on the CPU (spheres sorted by decreasing radius), z-slabs
    in parallel threads (one per core).

    Warp runs a CPU kernel on one thread and releases the GIL while it runs, so each slab's
    launch (all the spheres, painting only its planes; slab bounds on block multiples) takes a
    core.
    """
    import os
    from concurrent.futures import ThreadPoolExecutor

    from kernels.imaging import paint_spheres_sorted

    if not len(radii):
        return
    wp = warp()
    nz = target.shape[0]
    free_w, links_w = paint_free_blocks(target)
    b = PAINT_BLOCK
    spacing = wp.vec3(*vox)
    slabs = max(1, min(os.cpu_count() or 1, PAINT_THREADS, -(-nz // (4 * b))))
    per_slab = -(-nz // slabs)  # ceil
    step = -(-per_slab // b) * b  # slab height, rounded up to a multiple of the block
    # every slab walks all the spheres (the kernel clips each to its planes and skips those
    # that do not reach them): cheaper than selecting and copying each slab's
    centres_w = wp.array(np.ascontiguousarray(centres, dtype=np.int32), dtype=wp.vec3i,
                         device="cpu", copy=False)  # fmt: skip
    radii_w = wp.array(np.ascontiguousarray(radii, dtype=np.float32), dtype=float, device="cpu",
                       copy=False)  # fmt: skip
    wp.load_module(paint_spheres_sorted.module, device="cpu")

    def paint(z_lo):
        z_hi = min(z_lo + step, nz) - 1
        wp.launch(
            paint_spheres_sorted,
            dim=1,
            inputs=[centres_w, radii_w, spacing, z_lo, z_hi, free_w, links_w],
            outputs=[radius_map],
            device="cpu",
        )

    starts = range(0, nz, step)
    with ThreadPoolExecutor(len(starts)) as pool:
        list(pool.map(paint, starts))


@dataclass
class ValueCounts:
    """Distinct values of a map over a phase and how many voxels hold each (summable)."""

    values: np.ndarray  # (K,) float32, ascending
    counts: np.ndarray  # (K,) int64

    @classmethod
    def of(cls, values: np.ndarray) -> ValueCounts:
        v, c = np.unique(np.asarray(values, dtype=np.float32), return_counts=True)
        return cls(v, c.astype(np.int64))

    @classmethod
    def of_scratch(cls, values: np.ndarray) -> ValueCounts:
        """:meth:`of` a 1-D float32 array the caller no longer needs: sorted in place (no copy,
        as ``np.unique`` makes), then counted by runs."""
        if values.dtype != np.float32 or values.ndim != 1:
            return cls.of(values)
        values.sort()
        if not len(values):
            return cls(values, np.zeros(0, np.int64))
        starts = np.flatnonzero(values[1:] != values[:-1]) + 1
        edges = np.r_[0, starts, len(values)]
        return cls(values[edges[:-1]].copy(), np.diff(edges).astype(np.int64))

    @classmethod
    def merge(cls, parts) -> ValueCounts:
        parts = list(parts)
        if not parts:
            return cls(np.zeros(0, np.float32), np.zeros(0, np.int64))
        v = np.concatenate([p.values for p in parts])
        c = np.concatenate([p.counts for p in parts])
        u, inv = np.unique(v, return_inverse=True)
        return cls(u, np.bincount(inv, weights=c, minlength=len(u)).astype(np.int64))

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def quantile(self, q: float) -> float:
        """``np.percentile(values, 100 q)`` of the expanded values (linear interpolation)."""
        pos = q * (self.total - 1)
        lo, frac = int(math.floor(pos)), pos - math.floor(pos)
        cum = np.cumsum(self.counts)
        a = self.values[np.searchsorted(cum, lo, side="right")]
        b = self.values[np.searchsorted(cum, min(lo + 1, self.total - 1), side="right")]
        return float(a) + (float(b) - float(a)) * frac


def table_stats(table: ValueCounts, *, bins: int = 20) -> dict:
    """Mean, SD, max, percentiles and a volume-weighted histogram of a local-thickness map [mm].

    From the value table, so bricks and the whole volume give identical numbers;
    :func:`thickness_stats` is the same for a map held whole.
    """
    n = table.total
    if n == 0:
        raise ValueError("the phase is empty; no thickness to summarise")
    v = table.values.astype(np.float64)
    c = table.counts
    mean = float((v * c).sum() / n)
    sd = float(math.sqrt(max(0.0, float((c * (v - mean) ** 2).sum()) / n)))
    hi = float(v[-1])
    counts, edges = np.histogram(
        table.values, bins=bins, range=(0.0, hi if hi > 0 else 1.0), weights=c
    )
    return {
        "mean_mm": mean,
        "sd_mm": sd,
        "max_mm": hi,
        "d10_mm": table.quantile(0.10),
        "d50_mm": table.quantile(0.50),
        "d90_mm": table.quantile(0.90),
        "histogram": {
            "edges_mm": edges.tolist(),
            "volume_fraction": (counts / n).tolist(),
        },
    }


def thickness_stats(thickness: np.ndarray, phase: np.ndarray, *, bins: int = 20) -> dict:
    """Mean, SD, max, percentiles and a volume-weighted histogram of a local-thickness map [mm]
    over ``phase`` (:func:`table_stats` of its values)."""
    return table_stats(ValueCounts.of(thickness[phase]), bins=bins)


# --- surface ---------------------------------------------------------------------------------


def bone_surface(mask, voxel_size_mm, *, roi=None) -> tuple[float, float]:
    """Bone surface and the bone volume of the same region.

    Parameters
    ----------
    mask : (Z, Y, X) bool
    voxel_size_mm : float or (3,) float [mm]
    roi : (Z, Y, X) bool, optional

    Returns
    -------
    bs_mm2 : float [mm^2]
        Marching-cubes (level 0.5) area of the bone/pore interface, over the cells (2x2x2
        voxel cubes) whose corners are all in the ROI.
    bv_mm3 : float [mm^3]
        Bone volume over those cells: each bone voxel counts the fraction (k/8) of its eight
        cells that are used, i.e. the trapezoidal rule (interior voxels count whole).
    """
    from scipy import ndimage
    from skimage.measure import marching_cubes, mesh_surface_area

    mask, vox, roi = _prepare(mask, voxel_size_mm, roi)
    require_3d(mask, "bone surface (BS/BV)")
    if min(mask.shape) < 2:
        raise ValueError(f"bone surface needs at least 2 voxels on each axis, got {mask.shape}")
    # cell[i, j, k] covers voxels [i:i+2, j:j+2, k:k+2]; used when all 8 are in the ROI.
    cells = ndimage.minimum_filter(roi.astype(np.uint8), size=2, origin=-1, mode="constant")
    cells[-1, :, :] = 0
    cells[:, -1, :] = 0
    cells[:, :, -1] = 0
    cells = cells.astype(bool)
    weight = ndimage.correlate(
        cells.astype(np.float32), np.ones((2, 2, 2)), origin=0, mode="constant"
    )
    # correlate with origin 0 on a 2-kernel sums cells [i-1:i+1]: the cells containing voxel i.
    bv = float(weight[mask].sum() / 8.0) * float(np.prod(vox))
    bone = mask & roi
    if not bone.any():
        return 0.0, bv
    # scikit-image processes the cube [i:i+2, ...] when its mask is set at the far corner
    # [i+1, j+1, k+1]; shift the cell mask accordingly.
    far = np.zeros_like(cells)
    far[1:, 1:, 1:] = cells[:-1, :-1, :-1]
    try:
        verts, faces, _, _ = marching_cubes(
            bone.astype(np.float32), level=0.5, spacing=vox, mask=far, allow_degenerate=False
        )
    except (RuntimeError, ValueError):  # no interface at all
        return 0.0, bv
    return float(mesh_surface_area(verts, faces)), bv


# --- topology --------------------------------------------------------------------------------


def euler_number(mask, *, roi=None) -> int:
    """Euler characteristic of the bone, 26-connected (pores 6-connected)."""
    from skimage.measure import euler_number as skimage_euler

    mask, _, roi = _prepare(mask, 1.0, roi)
    require_3d(mask, "the Euler characteristic (3-D)")
    return int(skimage_euler(np.pad(mask & roi, 1), connectivity=3))


def bone_components(mask, *, roi=None) -> int:
    """Number of 26-connected bone pieces."""
    from scipy import ndimage

    mask, _, roi = _prepare(mask, 1.0, roi)
    _, n = ndimage.label(mask & roi, structure=np.ones((3, 3, 3), dtype=bool))
    return int(n)


def pore_connectivity(mask, *, roi=None) -> dict:
    """How much of the pore space is connected (6-connected) to the outside of the ROI.

    The outside is everything beyond the region of interest: pores on a face of the volume or
    next to a voxel outside the ROI touch it. Returns the connected fraction of the pore volume
    (``interconnectivity``), the number of pore components and of closed (isolated) pores.
    """
    from scipy import ndimage

    mask, _, roi = _prepare(mask, 1.0, roi)
    pores = ~mask & roi
    n_pores = int(np.count_nonzero(pores))
    if n_pores == 0:
        raise ValueError("there are no pores in the region of interest")
    labels, n = ndimage.label(pores)  # 6-connectivity (complement of 26-connected bone)
    outside = ~np.pad(roi, 1, constant_values=False)
    touching = ndimage.binary_dilation(outside)[1:-1, 1:-1, 1:-1] & pores
    open_ids = np.unique(labels[touching])
    open_ids = open_ids[open_ids > 0]
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    connected = int(sizes[open_ids].sum())
    return {
        "interconnectivity": connected / n_pores,
        "pore_components": int(n),
        "closed_pores": int(n - len(open_ids)),
        "connectivity": 6,
    }


# --- anisotropy ------------------------------------------------------------------------------


def _shifted_pairs(a: np.ndarray, d):
    """Views ``(a[p], a[p + d])`` over every ``p`` with both ends inside the array."""
    src, dst = [], []
    for step, n in zip(d, a.shape, strict=True):
        if step >= 0:
            src.append(slice(0, n - step))
            dst.append(slice(step, n))
        else:
            src.append(slice(-step, n))
            dst.append(slice(0, n + step))
    return a[tuple(src)], a[tuple(dst)]


def intercept_counts(mask, *, roi=None) -> tuple[np.ndarray, np.ndarray]:
    """Voxel pairs inside the ROI and bone/pore crossings along the 13 lattice directions.

    Returns
    -------
    pairs, crossings : (13,) int64
        For each of :data:`LATTICE_DIRECTIONS`: pairs ``(p, p + d)`` with both ends in the ROI,
        and those whose ends differ (one bone, one pore).
    """
    mask, _, roi = _prepare(mask, 1.0, roi)
    require_3d(mask, "the degree of anisotropy (3-D)")
    pairs, crossings = [], []
    for d in LATTICE_DIRECTIONS:
        m0, m1 = _shifted_pairs(mask, d)
        r0, r1 = _shifted_pairs(roi, d)
        both = r0 & r1
        pairs.append(np.count_nonzero(both))
        crossings.append(np.count_nonzero((m0 != m1) & both))
    return np.asarray(pairs, np.int64), np.asarray(crossings, np.int64)


def mean_intercept_lengths(mask, voxel_size_mm, *, roi=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean intercept length along the 13 lattice directions.

    Returns
    -------
    directions : (13, 3) float
        Unit vectors ``(z, y, x)`` in physical space.
    mil_mm : (13,) float [mm]
        Line length through the ROI per bone/pore interface crossing (inf where none).
    """
    pairs, crossings = intercept_counts(mask, roi=roi)
    return intercepts_to_mil(pairs, crossings, voxel_size_mm)


def intercepts_to_mil(pairs, crossings, voxel_size_mm) -> tuple[np.ndarray, np.ndarray]:
    """(directions, MIL [mm]) from :func:`intercept_counts` (summable over bricks)."""
    vox = voxel_triple(voxel_size_mm)
    dirs, mil = [], []
    for d, n_pairs, n_cross in zip(LATTICE_DIRECTIONS, pairs, crossings, strict=True):
        step = np.asarray(d, float) * vox
        length = float(np.linalg.norm(step))
        dirs.append(step / length)
        mil.append(int(n_pairs) * length / int(n_cross) if n_cross else np.inf)
    return np.asarray(dirs), np.asarray(mil)


def degree_of_anisotropy(mask, voxel_size_mm, *, roi=None) -> dict:
    """Degree of anisotropy from the MIL fabric tensor (see the module docstring)."""
    return anisotropy_from_mil(*mean_intercept_lengths(mask, voxel_size_mm, roi=roi))


def anisotropy_from_mil(n: np.ndarray, mil: np.ndarray) -> dict:
    """The DA report entry from the directions and mean intercept lengths."""
    y = np.where(np.isfinite(mil), 1.0 / np.where(np.isfinite(mil), mil, 1.0) ** 2, 0.0)
    a = np.stack(
        [
            n[:, 0] ** 2,
            n[:, 1] ** 2,
            n[:, 2] ** 2,
            2 * n[:, 0] * n[:, 1],
            2 * n[:, 0] * n[:, 2],
            2 * n[:, 1] * n[:, 2],
        ],
        axis=1,
    )
    c, *_ = np.linalg.lstsq(a, y, rcond=None)
    m = np.array([[c[0], c[3], c[4]], [c[3], c[1], c[5]], [c[4], c[5], c[2]]])
    lam, vec = np.linalg.eigh(m)
    lam = np.clip(lam, 0.0, None)
    if lam[-1] <= 0:
        raise ValueError("no bone/pore interface: the degree of anisotropy is undefined")
    da = 1.0 - lam[0] / lam[-1]
    ratio = float(np.sqrt(lam[-1] / lam[0])) if lam[0] > 0 else float("inf")
    return {
        "da": float(da),
        "da_mil_ratio": ratio,
        "fabric_eigenvalues_per_mm2": lam.tolist(),
        "main_direction_zyx": vec[:, 0].tolist(),  # longest MIL (smallest eigenvalue)
        "mil_mm": {
            "directions_zyx": n.tolist(),
            "values": [float(v) if np.isfinite(v) else None for v in mil],
        },
        "convention": "MIL fabric tensor, 13 directions; da = 1 - lambda_min/lambda_max",
    }


# --- the seed's 2-D measures -----------------------------------------------------------------


def slice_perimeter(mask2d, pixel_mm) -> float:
    """Perimeter [mm] of the bone in one slice (outer and inner boundaries).

    Square pixels: the Crofton estimate over 4 directions (scikit-image
    ``perimeter_crofton``; within about 1 % on discs and rings). Rectangular pixels: the length
    of the marching-squares contour at level 0.5 (pixel size taken into account; a few % long
    on staircase boundaries). The slice is padded with pore so every boundary closes.
    """
    from skimage.measure import find_contours, perimeter_crofton

    hy, hx = (float(v) for v in pixel_mm)
    padded = np.pad(np.asarray(mask2d, dtype=bool), 1)
    if abs(hy - hx) <= 1e-9 * max(hy, hx):
        return float(perimeter_crofton(padded, directions=4)) * hx
    total = 0.0
    for contour in find_contours(padded.astype(np.float32), 0.5):
        seg = np.diff(contour, axis=0) * (hy, hx)
        total += float(np.hypot(seg[:, 0], seg[:, 1]).sum())
    return total


CROFTON_WEIGHTS = np.array(
    [
        0.0,
        np.pi / 4 * (1 + 1 / np.sqrt(2)),
        np.pi / (4 * np.sqrt(2)),
        np.pi / (2 * np.sqrt(2)),
        0.0,
        np.pi / 4 * (1 + 1 / np.sqrt(2)),
        0.0,
        np.pi / (4 * np.sqrt(2)),
        np.pi / 4,
        np.pi / 2,
        np.pi / (4 * np.sqrt(2)),
        np.pi / (4 * np.sqrt(2)),
        np.pi / 4,
        np.pi / 2,
        0.0,
        0.0,
    ]
)
"""Crofton perimeter per 2x2 configuration, 4 directions (Lehmann & Legland 2012), in pixel
units: configuration ``p[y, x] + 2 p[y - 1, x] + 4 p[y, x - 1] + 8 p[y - 1, x - 1]`` (the
table scikit-image's ``perimeter_crofton`` uses)."""


def slab_perimeters(mask, pixel_mm) -> np.ndarray:
    """:func:`slice_perimeter` of every slice of a (Z, Y, X) bool slab [mm], at once.

    Square pixels: one histogram of 2x2 configurations per slice and the Crofton weights, the
    same sum as scikit-image's ``perimeter_crofton`` slice by slice. Rectangular pixels: the
    marching-squares contour of each slice.
    """
    mask = np.asarray(mask, dtype=bool)
    hy, hx = (float(v) for v in pixel_mm)
    if abs(hy - hx) > 1e-9 * max(hy, hx):
        return np.array([slice_perimeter(m, (hy, hx)) for m in mask], dtype=float)
    nz = mask.shape[0]
    p = np.pad(mask, ((0, 0), (1, 1), (1, 1))).view(np.uint8)
    code = p[:, 1:, 1:].astype(np.int64)
    code |= p[:, :-1, 1:] << 1
    code |= p[:, 1:, :-1] << 2
    code |= p[:, :-1, :-1] << 3
    code += (np.arange(nz, dtype=np.int64) * 16)[:, None, None]
    hist = np.bincount(code.ravel(), minlength=16 * nz).reshape(nz, 16)
    return np.array([float(CROFTON_WEIGHTS @ h) for h in hist]) * hx


def slab_mtpt(mask, pixel_mm) -> np.ndarray:
    """:func:`slice_mtpt`'s S/C [mm] of every slice of a (Z, Y, X) bool slab (NaN without
    bone)."""
    mask = np.asarray(mask, dtype=bool)
    hy, hx = (float(v) for v in pixel_mm)
    area = np.count_nonzero(mask, axis=(1, 2)).astype(float) * hy * hx
    out = np.full(mask.shape[0], np.nan)
    has = area > 0
    if has.any():
        out[has] = area[has] / slab_perimeters(mask[has], (hy, hx))
    return out


def slab_regions(mask, z0: int, voxel_size_mm, *, origin_mm=(0.0, 0.0, 0.0)):
    """:func:`slice_regions` of every slice of a (Z, Y, X) bool slab whose first slice is
    ``z0``: (regions per slice, their centroids in mm, slice by slice in label order)."""
    from scipy import ndimage

    vox = np.asarray(voxel_triple(voxel_size_mm))
    mask = np.asarray(mask, dtype=bool)
    planar = np.zeros((3, 3, 3), dtype=bool)
    planar[1] = True  # 8-connected within a slice, never across slices
    lab, n = ndimage.label(mask, structure=planar)
    counts = np.zeros(mask.shape[0], dtype=np.int64)
    if not n:
        return counts.tolist(), []
    z, y, x = np.nonzero(lab)
    ids = lab[z, y, x]
    size = np.bincount(ids, minlength=n + 1)[1:].astype(float)
    cy = np.bincount(ids, weights=y, minlength=n + 1)[1:] / size
    cx = np.bincount(ids, weights=x, minlength=n + 1)[1:] / size
    cz = np.empty(n, dtype=float)
    cz[ids - 1] = z  # every voxel of a region has its slice
    counts = np.bincount(cz.astype(np.int64), minlength=mask.shape[0])
    zyx = np.column_stack([cz + z0, cy, cx])
    return counts.tolist(), (np.asarray(origin_mm) + zyx * vox).tolist()


def slice_mtpt(mask2d, pixel_mm) -> tuple[float, float, float]:
    """(S [mm^2], C [mm], S/C [mm]) of one slice's bone (NaN S/C where there is no bone)."""
    hy, hx = pixel_mm
    area = float(np.count_nonzero(mask2d)) * hy * hx
    if area == 0:
        return 0.0, 0.0, float("nan")
    perim = slice_perimeter(mask2d, pixel_mm)
    return area, perim, area / perim


def mtpt(mask, voxel_size_mm, *, roi=None) -> dict:
    """MTPT = S/C per slice and its mean over the slices that hold bone (Shi et al. eq. 2)."""
    mask, vox, roi = _prepare(mask, voxel_size_mm, roi)
    return mtpt_summary(slab_mtpt(mask & roi, vox[1:]))


def mtpt_summary(per_slice) -> dict:
    """The MTPT report entry from the per-slice S/C values (NaN where a slice has no bone)."""
    vals = np.asarray(per_slice, dtype=float)
    ok = np.isfinite(vals)
    if not ok.any():
        raise ValueError("no slice holds bone; MTPT is undefined")
    return {
        "mean": float(vals[ok].mean()),
        "per_slice": [float(v) if np.isfinite(v) else None for v in vals],
        "perimeter_estimator": (
            "Crofton, 4 directions (square pixels); marching-squares contour length at 0.5 "
            "(rectangular pixels); slice padded with pore"
        ),
    }


def slice_regions(mask2d, z: int, voxel_size_mm, *, origin_mm=(0.0, 0.0, 0.0)):
    """8-connected bone regions of slice ``z``: their number and centroids (mm, z y x)."""
    from scipy import ndimage

    vox = np.asarray(voxel_triple(voxel_size_mm))
    lab, n = ndimage.label(mask2d, structure=np.ones((3, 3), dtype=bool))
    if not n:
        return 0, []
    cy_cx = np.asarray(ndimage.center_of_mass(lab > 0, lab, range(1, n + 1)), float)
    zyx = np.column_stack([np.full(n, z, float), cy_cx])
    return int(n), (np.asarray(origin_mm) + zyx * vox).tolist()


def trabecular_number(mask, voxel_size_mm, *, roi=None, origin_mm=(0.0, 0.0, 0.0)) -> dict:
    """TN: 8-connected bone regions per slice with their centroids in mm (z, y, x)."""
    mask, vox, roi = _prepare(mask, voxel_size_mm, roi)
    return tn_summary(*slab_regions(mask & roi, 0, vox, origin_mm=origin_mm))


def tn_summary(counts, centroids) -> dict:
    """The TN report entry from per-slice region counts and their centroids."""
    c = np.asarray(counts, float)
    return {
        "mean": float(c.mean()),
        "sd": float(c.std()),
        "per_slice": [int(v) for v in counts],
        "connectivity": 8,
        "centroids_mm": centroids,
    }
