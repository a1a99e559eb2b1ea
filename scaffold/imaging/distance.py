"""Exact Euclidean distance transform of a feature mask, separably, as Warp kernels.

The distance of a voxel is measured between voxel centres: from each voxel of a ``[z, y, x]``
volume to the nearest voxel whose ``features`` value is non-zero, with anisotropic voxel sizes
in mm. It is exact (the lower envelope of parabolas of Felzenszwalb & Huttenlocher, one pass
per axis; see :mod:`kernels.distance`), not a chamfer or a propagated approximation, and it
is what :func:`scipy.ndimage.distance_transform_edt` returns for ``~features`` (squared).

**Slabs give the whole volume's values.** Pass 1 runs along z over every plane of the
features given, passes 2 and 3 inside z-planes; each candidate is evaluated from its integer
offset (never from a position along the line) and the smallest is kept. So the transform of
the planes ``rows`` of a z-slab ``features[a:b]`` equals, bitwise, the whole volume's at every
voxel whose nearest features lie inside the slab and every feature outside is farther. A brick
whose features are read with a halo of ``H`` planes on each side therefore has the whole
volume's values at every voxel of its core whose distance is below ``(H + 1) h_z`` (the
features outside are then at least a plane farther), and the halo planes cost only their read
in pass 1 (``rows``: no distances are computed there). With integer voxel sizes the
arithmetic is exact, so ties with features outside change nothing either. The values do not
depend on how lines are split among CPU threads or CUDA launches, and the CPU and CUDA results
are the same bits (every product is exact in float64, so a fused multiply-add rounds like a
multiply and an add).

On the CPU each pass runs as one Warp launch per core over disjoint ranges of lines (Warp
runs a CPU launch on one thread and releases the GIL), on CUDA as one thread per line, in
chunks of lines whose envelope scratch stays below :data:`CUDA_SCRATCH_BYTES`. Memory: the
input, the float32 output (the passes run in place on it) and the scratch.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from scaffold.imaging.volume import voxel_triple
from scaffold.runtime.device import resolve_device, warp

if TYPE_CHECKING:
    import warp as wp

MAX_LINE = 1 << 14
"""Longest axis (voxels) for which every candidate's ``h^2 k^2`` is exact in float64."""

CUDA_SCRATCH_BYTES = 512 << 20
"""Bound (bytes) on the envelope scratch of one CUDA launch: 8 B per voxel of its lines."""

NO_FEATURE = float("inf")
"""The value of every voxel when ``features`` has no non-zero voxel at all."""


def _cpu_threads(lines: int) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, lines))


def _as_features(features, device):
    """The mask as a uint8 ``wp.array`` and its device; ``ValueError`` for anything else."""
    wp = warp()
    if isinstance(features, wp.array):
        if device is not None and resolve_device(device) != str(features.device):
            raise ValueError(
                f"features are on {features.device} but device={device!r} was asked for; "
                "the device comes from the array"
            )
        if features.ndim != 3:
            raise ValueError(f"features must be a 3-D [z, y, x] array, got shape {features.shape}")
        if features.dtype == wp.bool:
            features = features.view(wp.uint8)
        elif features.dtype != wp.uint8:
            raise ValueError(
                f"features must be uint8 or bool, got a wp.array of {features.dtype.__name__}"
            )
        return features, str(features.device)
    arr = np.asarray(features)
    if arr.ndim != 3:
        raise ValueError(f"features must be a 3-D [z, y, x] array, got shape {arr.shape}")
    if arr.dtype == np.bool_:
        arr = np.ascontiguousarray(arr).view(np.uint8)
    elif arr.dtype != np.uint8:
        raise ValueError(f"features must be uint8 or bool, got dtype {arr.dtype}")
    dev = resolve_device(device)
    arr = np.ascontiguousarray(arr)
    if dev == "cpu":
        return wp.array(arr, dtype=wp.uint8, device="cpu", copy=False), dev
    return wp.array(arr, dtype=wp.uint8, device=dev), dev


def distance_transform_sq(
    features: np.ndarray | wp.array,
    voxel_size_mm: float | Sequence[float],
    *,
    out: wp.array | None = None,
    device: str | None = None,
    rows: tuple[int, int] | None = None,
) -> wp.array:
    """Squared Euclidean distance from each voxel centre to the nearest feature voxel centre.

    Parameters
    ----------
    features : (Z, Y, X) uint8 or bool, ndarray or wp.array
        Feature voxels are those ``!= 0``. A ``wp.array`` is used where it lies (its device is
        the computation's); a NumPy array is copied to ``device`` (not copied on the CPU).
    voxel_size_mm : float or (3,) float [mm]
        Voxel size ``(z, y, x)``, positive; anisotropic sizes are exact.
    out : (R, Y, X) float32 wp.array, optional
        Where to write the result (on the computation's device); allocated if not given.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}, optional
        Device for NumPy input (default ``'cpu'``); with a ``wp.array`` it must be the array's
        or None.
    rows : (int, int), optional
        The planes ``[r0, r1)`` whose distances are wanted (``R = r1 - r0``; default all): the
        features of every plane count, but distances are computed only on these.

    Returns
    -------
    sq : (R, Y, X) float32 wp.array [mm^2]
        ``0`` on feature voxels, ``min |p - f|^2`` elsewhere (``p``, ``f`` voxel centres in mm);
        :data:`NO_FEATURE` (``+inf``) everywhere when there is no feature at all. Each value
        is the float64 candidate ``g + h^2 k^2`` of each pass rounded to float32, with ``h^2``
        taken to float32 precision (within about 2e-7 of the exact value; integers exactly
        below 2^24, for integer voxel sizes); ``out`` when given.

    Raises
    ------
    ValueError
        If ``features`` is not 3-D, not uint8/bool, has an axis longer than :data:`MAX_LINE`,
        if the voxel size is not positive and finite, ``rows`` is not a range of its planes, or
        ``out`` does not fit.
    """
    wp = warp()
    feats, dev = _as_features(features, device)
    vox = voxel_triple(voxel_size_mm)
    nz, ny, nx = (int(s) for s in feats.shape)
    if max(nz, ny, nx) > MAX_LINE:
        raise ValueError(f"features {(nz, ny, nx)} have an axis longer than {MAX_LINE} voxels")
    r0, r1 = (0, nz) if rows is None else (int(rows[0]), int(rows[1]))
    if not 0 <= r0 <= r1 <= nz:
        raise ValueError(f"rows {rows} are not a range of the features' {nz} planes")
    shape = (r1 - r0, ny, nx)
    if out is None:
        out = wp.empty(shape, dtype=wp.float32, device=dev)
    elif not (
        isinstance(out, wp.array)
        and out.dtype == wp.float32
        and tuple(out.shape) == shape
        and str(out.device) == dev
    ):
        raise ValueError(
            f"out must be a float32 wp.array of shape {shape} on {dev}, got "
            f"{type(out).__name__} {getattr(out, 'dtype', None)} {getattr(out, 'shape', None)}"
        )
    if min(shape) == 0:
        return out
    # h^2 rounded to float32, so that h^2 k^2 is exact in float64 (see kernels.distance).
    h2 = [wp.float64(float(np.float32(h * h))) for h in vox]
    from kernels.distance import envelope_pass_kernel, nearest_feature_z

    rz = shape[0]
    _run_lines(nearest_feature_z, [feats, h2[0], r0], out, lines=ny * nx, n=0, dev=dev)
    _run_lines(envelope_pass_kernel(1), [h2[1]], out, lines=rz * nx, n=ny, dev=dev)
    _run_lines(envelope_pass_kernel(2), [h2[2]], out, lines=rz * ny, n=nx, dev=dev)
    return out


def _scratch(n: int, threads: int, dev: str) -> list:
    """Envelope scratch ``(n, threads)`` int32 sites and float32 heights (none for ``n = 0``)."""
    wp = warp()
    if not n:
        return []
    return [
        wp.empty((n, threads), dtype=wp.int32, device=dev),
        wp.empty((n, threads), dtype=wp.float32, device=dev),
    ]


def _run_lines(kernel, head, out, *, lines: int, n: int, dev: str) -> None:
    """Launch ``kernel(*head, line0, lines_per_thread, [sites, heights,] out)`` over all lines.

    ``n`` is the line length of an envelope pass, 0 for the first pass (no scratch). On CUDA
    one thread per line (:func:`_launch_per_line`); on the CPU one launch per core, each over
    a contiguous range of lines, in threads.
    """
    if dev != "cpu":
        chunk = max(1, CUDA_SCRATCH_BYTES // (8 * max(n, 1)))
        _launch_per_line(kernel, head, out, lines=lines, n=n, dev=dev, chunk=chunk)
        return
    from concurrent.futures import ThreadPoolExecutor

    wp = warp()
    threads = _cpu_threads(lines)
    bounds = [lines * i // threads for i in range(threads + 1)]
    buffers = [_scratch(n, 1, dev) for _ in range(threads)]

    def run(i):
        line0, count = bounds[i], bounds[i + 1] - bounds[i]
        wp.launch(
            kernel,
            dim=1,
            inputs=[*head, line0, count, *buffers[i]],
            outputs=[out],
            device=dev,
        )

    if threads == 1:
        run(0)
    else:
        wp.load_module(kernel.module, device=dev)  # compile or load once, before the threads
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(run, range(threads)))


def _launch_per_line(kernel, head, out, *, lines: int, n: int, dev: str, chunk: int) -> None:
    """One thread per line, ``chunk`` lines a launch sharing one ``(n, chunk)`` scratch."""
    wp = warp()
    chunk = max(1, min(lines, chunk))
    buffers = _scratch(n, chunk, dev)
    for line0 in range(0, lines, chunk):
        wp.launch(
            kernel,
            dim=min(chunk, lines - line0),
            inputs=[*head, line0, 1, *buffers],
            outputs=[out],
            device=dev,
        )


def distance_transform(
    features: np.ndarray | wp.array,
    voxel_size_mm: float | Sequence[float],
    *,
    device: str | None = None,
    rows: tuple[int, int] | None = None,
) -> np.ndarray:
    """Euclidean distance [mm] from each voxel centre to the nearest feature voxel centre.

    The square root of :func:`distance_transform_sq` (``rows``: only those planes, every
    plane's features counted), as a NumPy array on the host.

    Parameters
    ----------
    features : (Z, Y, X) uint8 or bool, ndarray or wp.array
        Feature voxels are those ``!= 0``.
    voxel_size_mm : float or (3,) float [mm]
        Voxel size ``(z, y, x)``.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}, optional
        Where to compute (NumPy input; default ``'cpu'``).

    Returns
    -------
    dist : (R, Y, X) float32 ndarray [mm]
        0 on features; ``+inf`` everywhere when there is no feature.
    """
    # On the CPU ``numpy()`` is a view that keeps the Warp array alive; on CUDA a host copy.
    host = distance_transform_sq(features, voxel_size_mm, device=device, rows=rows).numpy()
    return np.sqrt(host, out=host)
