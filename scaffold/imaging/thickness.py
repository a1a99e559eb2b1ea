"""Local thickness brick by brick, exact across brick seams (Tb.Th, Tb.Sp, pore sizes).

The definition is :func:`scaffold.imaging.morphometry.local_thickness`'s (Hildebrand &
Ruegsegger, spheres centred on voxel centres, radius = Euclidean distance to the nearest
other-phase voxel centre in the ROI). A brick's thickness needs:

1. the distance ``D`` exact on every centre whose sphere can reach the core. A slab's distance
   is exact at a voxel when it is no larger than the voxel's distance to the slab's cut ends
   (the true nearest voxel cannot lie beyond them); a first pass finds the largest distance
   ``R`` of the whole volume with halos grown until every core is exact;
2. then centres within ``P = floor(R / h_z) + 1`` slices of the core (a sphere reaches at most
   ``R``), their ridge test needs ``D`` on ``RIDGE_HOOD`` more slices, and those distances are
   exact with ``ceil(R / h_z) + 1`` slices beyond: the slab is the core with
   ``P + RIDGE_HOOD + ceil(R / h_z) + 1`` slices each side;
3. the ridge spheres of those centres are painted onto the core only.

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
"""Host memory of the thickness pass per slab voxel: masks, the distances (float32) and their
ridge, the painter's row links (int32) and the radius map."""

PAINT_ON_DEVICE = True
"""On CUDA, paint the spheres on the GPU (one launch per distinct radius, largest first, the
spheres of a radius in parallel) rather than with the CPU's sorted painter; both give the same
map."""

FIRST_HALO = 16
"""Slices of halo the first distance pass starts with (doubled where a core is not exact)."""


def distance_to_other(other: np.ndarray, voxel_size_mm, *, device="cpu") -> np.ndarray:
    """Euclidean distance [mm] (float32, exact; Warp kernels on ``device``) from each voxel
    centre to the nearest ``other`` voxel centre; +inf everywhere when ``other`` is empty."""
    from scaffold.imaging.distance import distance_transform

    return distance_transform(other, voxel_size_mm, device=device)


def exact_rows(dist: np.ndarray, a: int, b: int, nz: int, hz: float) -> np.ndarray:
    """Per voxel of slab ``[a, b)``: whether its distance is certainly the whole volume's.

    True where ``dist`` is no more than the distance to the slab's cut ends (a slab end on the
    volume's boundary is no cut).
    """
    z = np.arange(a, b, dtype=np.float64)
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


def max_radius_brick(
    brick, *, inp, phase: str, first_halo: int = FIRST_HALO
) -> tuple[float, int, bool, bool]:
    """(largest exact distance over the core's phase voxels [mm], halo used, any target,
    any other-phase voxel) for one brick: pass 1, starting from ``first_halo`` slices."""
    nz = inp.volume.shape[0]
    hz = inp.volume.voxel_size_mm[0]
    halo = max(1, int(first_halo))
    while True:
        a, b = brick.reach(halo, nz)
        s = _phase_slab(inp, a, b, phase)
        core = slice(brick.z0 - a, brick.z1 - a)
        target = s.target[core]
        if not target.any():
            return 0.0, halo, False, bool(s.other.any())
        dist = distance_to_other(s.other, inp.volume.voxel_size_mm, device=inp.device)
        exact = exact_rows(dist, a, b, nz, hz)[core]
        if (exact | ~target).all() or (a == 0 and b == nz):
            d = dist[core][target]
            return float(d.max()), halo, True, bool(s.other.any())
        halo *= 2


def paint_halo(radius_mm: float, hz: float, hood: int) -> tuple[int, int]:
    """(centre reach P, slab halo) in slices for spheres up to ``radius_mm`` (module doc)."""
    p = int(math.floor(radius_mm / hz)) + 1
    return p, p + hood + int(math.ceil(radius_mm / hz)) + 1


@dataclass
class BrickThickness:
    """A brick's local-thickness part."""

    table: ValueCounts
    shown: np.ndarray | None  # (Y, X) float32 map of the shown slice, when it is in the core
    ridge_spheres: int
    core_map: np.ndarray | None = None  # (core, Y, X) float32, when asked for
    radius_mm: float = 0.0  # the largest sphere the brick was painted for


def thickness_brick(
    brick, *, inp, phase: str, radius_mm: float, shown: int | None = None, keep: bool = False
) -> BrickThickness:
    """Local thickness [mm] of the core's ``phase`` voxels (pass 2, see the module doc).

    ``keep`` returns the core's whole map too (``core_map``). ``radius_mm=None`` takes a brick
    that is the whole volume and finds the largest sphere itself (no first pass needed).
    """
    from scaffold.imaging import morphometry as morph

    wp = warp()
    dev = resolve_device(inp.device)
    vol = inp.volume
    nz = vol.shape[0]
    vox = vol.voxel_size_mm
    whole = radius_mm is None
    if whole and (brick.z0, brick.z1) != (0, nz):
        raise ValueError("radius_mm=None (found here) needs the brick to be the whole volume")
    reach, halo = (nz, nz) if whole else paint_halo(radius_mm, vox[0], morph.RIDGE_HOOD)
    a, b = brick.reach(halo, nz)
    s = _phase_slab(inp, a, b, phase)
    c0, c1 = brick.z0 - a, brick.z1 - a
    target_core = s.target[c0:c1]
    if not target_core.any():
        zero = np.zeros(target_core.shape, np.float32)
        inside = shown is not None and brick.z0 <= shown < brick.z1
        view = zero[shown - brick.z0] if inside else None
        return BrickThickness(ValueCounts.of(zero[:0]), view, 0, zero if keep else None)
    if whole and not s.other.any():
        raise ValueError("the region holds only one phase; local thickness needs both")
    dist = distance_to_other(s.other, vox, device=dev)
    dist[~s.target] = 0.0
    if whole:  # the whole volume: every distance is exact, the largest is the reach
        radius_mm = float(dist.max())
    # centres that can reach the core, and the ridge test on them
    p0, p1 = max(0, c0 - reach), min(b - a, c1 + reach)
    h0, h1 = max(0, p0 - morph.RIDGE_HOOD), min(b - a, p1 + morph.RIDGE_HOOD)
    sub = np.ascontiguousarray(dist[h0:h1])
    sub[~np.isfinite(sub)] = 0.0  # cannot happen for a phase voxel with an other phase
    del dist
    dist_w = wp.array(sub, dtype=float, device=dev)
    ridge_w = morph.distance_ridge_flags(dist_w, float(radius_mm), vox)
    ridge = ridge_w.numpy()
    del ridge_w, dist_w
    ridge[: p0 - h0] = 0
    ridge[p1 - h0 :] = 0
    centres = np.argwhere(ridge).astype(np.int32)
    del ridge
    radii = sub[tuple(centres.T)].astype(np.float32)
    del sub
    centres[:, 0] += h0 - c0  # into core coordinates
    on_device = PAINT_ON_DEVICE and not wp.get_device(dev).is_cpu
    radius = wp.zeros(target_core.shape, dtype=float, device=dev if on_device else "cpu")
    morph.paint_ridge_spheres(centres, radii, target_core, vox, radius)
    thick = 2.0 * radius.numpy()
    thick[~target_core] = 0.0
    view = None
    if shown is not None and brick.z0 <= shown < brick.z1:
        view = thick[shown - brick.z0].copy()
    return BrickThickness(
        ValueCounts.of(thick[target_core]),
        view,
        len(centres),
        thick if keep else None,
        radius_mm=float(radius_mm),
    )
