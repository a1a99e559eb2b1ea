"""Slab readers: picklable callables that read z-slices of one file, and what an opener returns.

A slab reader is ``reader(z0, z1) -> (z1 - z0, Y, X)`` array in the file's own dtype (native byte
order). It keeps a path and a few parameters and opens the file inside each call, so that it can
be pickled and sent to another process (:class:`scaffold.imaging.volume.LazyVolume`).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np


class Opened(NamedTuple):
    """What a format opener found in a file's header, before any pixel data is read.

    Attributes
    ----------
    shape : (3,) int
        ``(Z, Y, X)`` voxels.
    dtype : numpy.dtype
        What ``reader`` returns.
    reader : callable(z0, z1) -> ndarray
        Reads slices ``z0 .. z1 - 1``.
    voxel : (3,) float [mm] or None
        Voxel size ``(z, y, x)`` from the file, None where the file records none.
    meta : dict
        JSON-friendly facts for the report (``format``, ``units``, ``orientation``, ...).
    """

    shape: tuple[int, int, int]
    dtype: np.dtype
    reader: object
    voxel: tuple[float, float, float] | None
    meta: dict


def native(dtype) -> np.dtype:
    """``dtype`` in the machine's byte order (what the readers return)."""
    dtype = np.dtype(dtype)
    return dtype if dtype.byteorder in ("=", "|") else dtype.newbyteorder("=")


def check_length(path, offset: int, nbytes: int) -> None:
    """Refuse a file shorter than its header says (``offset + nbytes`` bytes).

    Raises
    ------
    ValueError
        Naming the file and both sizes.
    """
    size = os.path.getsize(path)
    if offset + nbytes > size:
        raise ValueError(
            f"{path}: the file is truncated: its header describes {offset + nbytes} bytes "
            f"(image data from byte {offset}) but the file has {size}"
        )


class RawSlabs:
    """Slices of an uncompressed C-ordered ``(Z, Y, X)`` array at a byte offset of a file.

    Each call memory-maps the slices asked for (``numpy.memmap`` at ``offset`` plus the bytes
    before ``z0``) and copies them out in native byte order.
    """

    def __init__(self, path, offset: int, shape, dtype):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.offset = int(offset)
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        plane = self.shape[1] * self.shape[2] * self.dtype.itemsize
        try:
            mm = np.memmap(
                self.path,
                dtype=self.dtype,
                mode="r",
                offset=self.offset + z0 * plane,
                shape=(z1 - z0, *self.shape[1:]),
            )
        except ValueError:  # numpy: "mmap length is greater than file size"
            check_length(self.path, self.offset, plane * self.shape[0])
            raise
        out = np.array(mm, dtype=native(self.dtype))
        del mm
        return out


class FlippedSlabs:
    """Another slab reader with some axes reversed (``flips`` in ``(z, y, x)`` order)."""

    def __init__(self, reader, nz: int, flips):
        self.reader = reader
        self.nz = int(nz)
        self.flips = tuple(bool(f) for f in flips)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        fz, fy, fx = self.flips
        if fz:
            data = self.reader(self.nz - z1, self.nz - z0)[::-1]
        else:
            data = self.reader(z0, z1)
        if fy:
            data = data[:, ::-1]
        if fx:
            data = data[:, :, ::-1]
        return np.ascontiguousarray(data)


def _integral(values) -> bool:
    return all(float(v).is_integer() for v in values)


def rescaled_dtype(raw_dtype, slopes, intercepts, raw_range=None) -> np.dtype:
    """The dtype of ``raw * slope + intercept`` (DICOM modality rescale, NIfTI scaling).

    Parameters
    ----------
    raw_dtype : numpy.dtype
        The stored values' dtype.
    slopes, intercepts : sequence of float
        One per slice (or one for all).
    raw_range : (lo, hi), optional
        The stored values' possible range (from DICOM ``BitsStored``); default the dtype's.

    Returns
    -------
    numpy.dtype
        ``raw_dtype`` where every slope is 1 and every intercept 0; int16 where slopes and
        intercepts are integers and every possible value fits int16, else int32 where it fits
        that (exact either way); float32 otherwise (float64 for float64 data).
    """
    raw_dtype = np.dtype(raw_dtype)
    slopes = [float(s) for s in slopes]
    intercepts = [float(b) for b in intercepts]
    if all(s == 1.0 for s in slopes) and all(b == 0.0 for b in intercepts):
        return native(raw_dtype)
    if np.issubdtype(raw_dtype, np.integer) and _integral(slopes) and _integral(intercepts):
        info = np.iinfo(raw_dtype)
        lo, hi = raw_range if raw_range is not None else (int(info.min), int(info.max))
        ends = [s * v + b for s, b in zip(slopes, intercepts, strict=True) for v in (lo, hi)]
        for candidate in (np.int16, np.int32):
            c = np.iinfo(candidate)
            if c.min <= min(ends) and max(ends) <= c.max:
                return np.dtype(candidate)
    if raw_dtype == np.float64:
        return np.dtype(np.float64)
    return np.dtype(np.float32)


def rescale(raw: np.ndarray, slope: float, intercept: float, dtype) -> np.ndarray:
    """``raw * slope + intercept`` in ``dtype`` (exact integers for an integer ``dtype``)."""
    dtype = np.dtype(dtype)
    if float(slope) == 1.0 and float(intercept) == 0.0:
        return raw.astype(dtype, copy=False)
    if np.issubdtype(dtype, np.integer):
        return (raw.astype(np.int64) * int(slope) + int(intercept)).astype(dtype)
    f = np.float64 if dtype == np.float64 else np.float32
    return (raw.astype(f) * f(slope) + f(intercept)).astype(dtype, copy=False)


def grey2d(img: np.ndarray, name: str) -> np.ndarray:
    """A 2-D grey image from a grey, RGB or RGBA one (ITU-R 709 luma, the scale kept)."""
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        rgb = img[..., :3].astype(np.float64)
        img = rgb @ np.array([0.2125, 0.7154, 0.0721])
    if img.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D image, got shape {img.shape}")
    return img
