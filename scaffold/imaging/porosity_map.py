"""Local porosity maps: the pore fraction in a moving window around every voxel (Warp kernels).

The map is what a graded scaffold follows: ``scaffold generate --porosity MAP.npz`` and
``scaffold toolpath`` read it (through :mod:`scaffold.io.maps`). The window is a box of
``2 h + 1`` voxels per axis, ``h = round(window_mm / (2 voxel))``, clipped at the volume's edge and
to the region of interest: porosity = pore voxels / ROI voxels in the window. Voxels outside the
ROI are NaN (no data). For one 2-D image the window is in-plane only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scaffold.imaging.volume import voxel_triple
from scaffold.runtime.device import resolve_device, split_launch, warp


@dataclass(frozen=True, kw_only=True)
class PorosityMap:
    """A porosity field on a voxel grid.

    Attributes
    ----------
    porosity : (Z, Y, X) float32
        Void fraction in [0, 1]; NaN outside the region of interest (no data).
    voxel_size_mm : (3,) float [mm]
        Grid spacing ``(z, y, x)``.
    origin_mm : (3,) float [mm]
        Position of the centre of voxel ``[0, 0, 0]``, ``(z, y, x)``.
    window_mm : (3,) float [mm]
        The window actually used, ``(2 h + 1) * voxel`` per axis (0 where not known, e.g. a map
        read from a plain array).
    """

    porosity: np.ndarray
    voxel_size_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    window_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        p = np.asarray(self.porosity, dtype=np.float32)
        if p.ndim == 2:
            p = p[np.newaxis]
        if p.ndim != 3 or p.size == 0:
            raise ValueError(f"a porosity map is a [z, y, x] array, got shape {p.shape}")
        finite = p[np.isfinite(p)]
        if finite.size == 0:
            raise ValueError("the porosity map holds no finite value")
        if finite.min() < 0 or finite.max() > 1:
            raise ValueError(
                f"porosity is a void fraction in [0, 1], the map ranges "
                f"{finite.min():g} to {finite.max():g}"
            )
        object.__setattr__(self, "porosity", p)
        object.__setattr__(self, "voxel_size_mm", voxel_triple(self.voxel_size_mm))
        object.__setattr__(self, "origin_mm", tuple(float(v) for v in self.origin_mm))
        object.__setattr__(self, "window_mm", tuple(float(v) for v in self.window_mm))


def window_half_widths(voxel_size_mm, window_mm, *, planar: bool = False) -> tuple[int, int, int]:
    """Half-widths ``h`` (voxels, z y x) of a box window of edge ``window_mm``."""
    vox = voxel_triple(voxel_size_mm)
    win = voxel_triple(window_mm, name="window")
    h = tuple(int(round(w / (2 * v))) for w, v in zip(win, vox, strict=True))
    return (0, h[1], h[2]) if planar else h


def window_fraction(
    phase: np.ndarray,
    half: tuple[int, int, int],
    *,
    roi: np.ndarray | None = None,
    device="cpu",
    at: tuple[slice, slice, slice] | None = None,
) -> np.ndarray:
    """Fraction of ``phase`` voxels among ROI voxels in a ``(2h+1)^3`` box around each voxel.

    Parameters
    ----------
    phase : (Z, Y, X) bool
        The phase counted (pores, for a porosity map).
    half : (3,) int
        Half-widths of the box (voxels, z y x); 0 = no extent along that axis.
    roi : (Z, Y, X) bool, optional
        Voxels that count (default all); the result is NaN outside it.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    at : (3,) slice, optional
        Only these samples of the result (basic slices, one per axis, steps > 0): the
        same floats as ``window_fraction(...)[at]``, without the voxels in between (a
        strided map, e.g. ``--map-stride``).

    Returns
    -------
    fraction : (Z, Y, X) float32
        In [0, 1]; NaN outside ``roi``. With ``at``, the shape of the slices.

    Notes
    -----
    On ``'cpu'`` an in-plane window (``half[0] == 0``) is summed in NumPy, without Warp
    (:func:`_planar_fraction`), and so is any window sampled ``at`` points
    (:func:`_sampled_fraction`: running sums along x, y and z, each kept only where the
    next axis needs it): the same counts and the same float32 division, so the same
    floats as the kernels.
    """
    phase = np.asarray(phase, dtype=bool)
    if phase.ndim != 3:
        raise ValueError(f"expected a [z, y, x] mask, got shape {phase.shape}")
    if phase.size >= 2**31:
        raise ValueError(f"volume of {phase.size} voxels is too large for 32-bit window counts")
    half = tuple(int(h) for h in half)
    if len(half) != 3 or min(half) < 0:
        raise ValueError(f"half-widths must be three integers >= 0, got {half}")
    if roi is not None:
        roi = np.asarray(roi, dtype=bool)
        if roi.shape != phase.shape:
            raise ValueError(f"ROI shape {roi.shape} does not match the mask {phase.shape}")
    on_cpu = str(device).strip().lower() == "cpu"
    if at is not None:
        if len(at) != 3 or any(not isinstance(a, slice) or (a.step or 1) < 1 for a in at):
            raise ValueError(f"'at' must be three slices with positive steps, got {at!r}")
        if on_cpu:
            keep = [range(*a.indices(n)) for a, n in zip(at, phase.shape, strict=True)]
            return _sampled_fraction(phase, half, roi, keep)
        return window_fraction(phase, half, roi=roi, device=device)[tuple(at)].copy()
    if half[0] == 0 and on_cpu:
        return _planar_fraction(phase, half[1:], roi)
    from kernels.imaging import box_count_kernel, box_sweep_kernel, window_fraction_box
    from kernels.imaging import window_fraction as fraction_kernel

    wp = warp()
    dev = resolve_device(device)

    host = dev == "cpu"  # Warp's CPU arrays can be the NumPy temporaries themselves (no copy)
    nz, ny, nx = phase.shape

    def box_sum(mask: np.ndarray):
        a = wp.array(mask.astype(np.int32), dtype=wp.int32, device=dev, copy=not host)
        b = None
        # x: one thread per line; z and y: row recurrences (memory walked along x). An axis
        # without extent (h = 0, e.g. a planar map's z) is skipped: its sums are the values.
        # The x and y passes split over z, the z pass over y (the lines are independent).
        passes = (  # kernel, half-width, axis split, launched over lines (z, y) or planes
            (box_count_kernel(2), half[2], 0, True),
            (box_sweep_kernel(1), half[1], 0, False),
            (box_sweep_kernel(0), half[0], 1, False),
        )
        for kernel, h, axis, lines in passes:
            if h == 0:
                continue
            b = wp.empty_like(a) if b is None else b
            x, y = a, b

            def part(lo, hi, kernel=kernel, h=h, axis=axis, lines=lines, x=x, y=y):
                cut = (slice(lo, hi),) if axis == 0 else (slice(None), slice(lo, hi))
                dim = (hi - lo, ny) if lines else hi - lo
                wp.launch(kernel, dim=dim, inputs=[x[cut], h], outputs=[y[cut]], device=dev)

            split_launch(part, (nz, ny)[axis], kernel, dev)
            a, b = b, a
        return a

    out = wp.empty(phase.shape, dtype=float, device=dev)
    if roi is None:
        hits = box_sum(phase)

        def fraction(lo, hi):
            wp.launch(window_fraction_box, dim=(hi - lo, ny, nx),
                      inputs=[hits, wp.vec3i(*half), lo], outputs=[out], device=dev)  # fmt: skip

        split_launch(fraction, nz, window_fraction_box, dev)
        return out.numpy()
    hits = box_sum(phase & roi)
    valid = box_sum(roi)
    inside_w = wp.array(roi.astype(np.uint8), dtype=wp.uint8, device=dev, copy=not host)

    def fraction(lo, hi):
        wp.launch(fraction_kernel, dim=(hi - lo, ny, nx),
                  inputs=[hits[lo:hi], valid[lo:hi], inside_w[lo:hi]], outputs=[out[lo:hi]],
                  device=dev)  # fmt: skip

    split_launch(fraction, nz, fraction_kernel, dev)
    return out.numpy()


def _unsigned_for(top: int):
    """The smallest unsigned NumPy type that holds ``0 .. top``."""
    return np.uint16 if top < 2**16 else np.uint32 if top < 2**32 else np.uint64


def _sums_along(values: np.ndarray, axis: int, h: int, keep: range, dtype) -> np.ndarray:
    """Window sums ``[i - h, i + h]`` (clipped to the axis) of ``values`` along ``axis``, only
    at the indices ``keep``, in ``dtype`` (exact: no running sum exceeds it)."""

    def cut(start, stop, step=None):
        return (slice(None),) * axis + (slice(start, stop, step),)

    if h == 0:
        return values[cut(keep.start, keep.stop, keep.step)].astype(dtype, copy=False)
    n = values.shape[axis]
    shape = list(values.shape)
    shape[axis] = n + 2 * h + 1
    prefix = np.zeros(shape, dtype)  # h + 1 zeros, the n running sums, h copies of the total
    if axis == values.ndim - 1:
        np.cumsum(values, axis=axis, dtype=dtype, out=prefix[cut(h + 1, h + 1 + n)])
    else:  # a recurrence over the axis's planes walks memory along the last axis (2-3x faster)
        run, step = np.moveaxis(prefix, axis, 0), np.moveaxis(values, axis, 0)  # views
        for i in range(n):
            np.add(run[h + i], step[i], out=run[h + 1 + i])
    prefix[cut(h + 1 + n, None)] = prefix[cut(h + n, h + 1 + n)]
    # the sum at i is prefix[i + 2h + 1] - prefix[i]
    w = 2 * h + 1
    return (
        prefix[cut(keep.start + w, keep.stop + w, keep.step)]
        - prefix[cut(keep.start, keep.stop, keep.step)]
    )


def _sampled_box_sums(mask: np.ndarray, half, keep) -> np.ndarray:
    """Box sums of a ``(Z, Y, X)`` bool mask, windows ``2 h + 1`` clipped at the edges, at
    the samples ``keep`` (ranges z, y, x): along x at every row, along y on the kept
    columns, along z on the kept rows and columns."""
    (hz, hy, hx), (kz, ky, kx) = half, keep
    nz, ny, nx = mask.shape
    wx, wy = min(2 * hx + 1, nx), min(2 * hy + 1, ny)
    sx = _sums_along(mask, 2, hx, kx, _unsigned_for(nx))
    sy = _sums_along(sx, 1, hy, ky, _unsigned_for(wx * ny))
    del sx
    return _sums_along(sy, 0, hz, kz, _unsigned_for(wx * wy * nz))


def _clipped_widths(n: int, h: int, keep: range) -> np.ndarray:
    """Voxels of the window ``[i - h, i + h]`` inside ``0 .. n - 1`` at each ``i`` of ``keep``."""
    i = np.arange(keep.start, keep.stop, keep.step)
    return np.minimum(i + h, n - 1) - np.maximum(i - h, 0) + 1


def _sampled_fraction(phase: np.ndarray, half, roi: np.ndarray | None, keep) -> np.ndarray:
    """:func:`window_fraction` at the samples ``keep`` (ranges z, y, x), in NumPy.

    The counts are the kernels' integers (exact sums in unsigned types wide enough), and
    each fraction is the same float32 division (``float32(hits) / float32(valid)``, exact
    integers below 2^24; NaN outside the ROI or where the window holds no ROI voxel), so the
    result is bit for bit the kernels'."""
    out = np.empty(tuple(len(k) for k in keep), np.float32)
    if roi is None or roi.all():
        hits = _sampled_box_sums(phase, half, keep)
        wz, wy, wx = (
            _clipped_widths(n, h, k).astype(np.float32)  # exact: window sizes below 2^24
            for n, h, k in zip(phase.shape, half, keep, strict=True)
        )
        plane = wy[:, None] * wx[None, :]
        for i, w in enumerate(wz):  # plane by plane: no full-size array of window sizes
            np.divide(hits[i], w * plane, out=out[i], dtype=np.float32)
        return out
    hits = _sampled_box_sums(phase & roi, half, keep)
    valid = _sampled_box_sums(roi, half, keep)
    inside = roi[tuple(slice(k.start, k.stop, k.step) for k in keep)]
    out.fill(np.nan)
    np.divide(hits, valid, out=out, where=inside & (valid > 0), dtype=np.float32)
    return out


def _planar_fraction(phase: np.ndarray, half: tuple[int, int], roi: np.ndarray | None):
    """:func:`window_fraction` for an in-plane window (``half = (hy, hx)``) on the CPU, in NumPy:
    :func:`_sampled_fraction` at every voxel, a few planes (about a million voxels) at a
    time. Cheaper here than the kernels' threads, and needs no Warp start-up."""
    nz, ny, nx = phase.shape
    out = np.empty(phase.shape, np.float32)
    chunk = max(1, 2**20 // max(1, ny * nx))
    for z0 in range(0, nz, chunk):
        z1 = min(nz, z0 + chunk)
        inside = None if roi is None else roi[z0:z1]
        keep = (range(z1 - z0), range(ny), range(nx))
        out[z0:z1] = _sampled_fraction(phase[z0:z1], (0, *half), inside, keep)
    return out


def porosity_map(
    mask: np.ndarray,
    voxel_size_mm,
    *,
    window_mm,
    roi: np.ndarray | None = None,
    origin_mm=(0.0, 0.0, 0.0),
    planar: bool = False,
    device="cpu",
) -> PorosityMap:
    """Moving-window porosity (pore fraction) of a segmentation.

    Parameters
    ----------
    mask : (Z, Y, X) bool
        True = bone (solid).
    voxel_size_mm : float or (3,) float [mm]
        ``(z, y, x)``.
    window_mm : float or (3,) float [mm]
        Window edge; rounded to an odd number of voxels per axis.
    roi : (Z, Y, X) bool, optional
        Region of interest; NaN outside.
    origin_mm : (3,) float [mm]
        Centre of voxel ``[0, 0, 0]`` (carried into the map).
    planar : bool
        In-plane window only (per-slice 2-D maps). Forced for a single slice.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}

    Returns
    -------
    PorosityMap
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim == 2:
        mask = mask[np.newaxis]
    vox = voxel_triple(voxel_size_mm)
    planar = planar or mask.shape[0] == 1
    half = window_half_widths(vox, window_mm, planar=planar)
    frac = window_fraction(~mask, half, roi=roi, device=device)
    used = tuple((2 * h + 1) * v for h, v in zip(half, vox, strict=True))
    if planar:
        used = (0.0, used[1], used[2])
    return PorosityMap(porosity=frac, voxel_size_mm=vox, origin_mm=origin_mm, window_mm=used)
