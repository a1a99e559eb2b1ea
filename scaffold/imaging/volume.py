"""A grey-value image volume with its geometry (millimetres, indexed ``[z, y, x]``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


def voxel_triple(value, *, name: str = "voxel size") -> tuple[float, float, float]:
    """``(z, y, x)`` voxel size in mm from one number or three; positive and finite.

    Raises
    ------
    ValueError
        For anything else, saying what was received.
    """
    if isinstance(value, (int, float, np.integer, np.floating)):
        value = (value, value, value)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a number or three numbers (z y x), got {value!r}"
        ) from None
    if len(out) != 3:
        raise ValueError(f"{name} must be one number or three (z y x), got {len(out)} values")
    if not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError(f"{name} must be positive and finite (mm), got {out}")
    return out


@dataclass(frozen=True, kw_only=True)
class Volume:
    """An image volume.

    Attributes
    ----------
    data : (Z, Y, X) ndarray
        Grey values indexed ``[z, y, x]``; a single 2-D image has shape ``(1, Y, X)``.
    voxel_size_mm : (3,) float [mm]
        Voxel size along ``(z, y, x)``; for a single 2-D image the z entry is the slice thickness
        if known (it is not used by 2-D measures).
    origin_mm : (3,) float [mm]
        Position of voxel ``[0, 0, 0]``'s centre, ``(z, y, x)``.
    source : str
        Where the data came from (file name, format).
    meta : dict
        Anything else worth reporting, e.g. ``{'units': 'HU'}``.
    """

    data: np.ndarray
    voxel_size_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        data = np.asarray(self.data)
        if data.ndim == 2:
            data = data[np.newaxis]
        if data.ndim != 3:
            raise ValueError(
                f"a volume is a 2-D image or a 3-D stack [z, y, x], got {data.ndim} dimensions "
                f"(shape {data.shape})"
            )
        if data.size == 0:
            raise ValueError(f"the image is empty (shape {data.shape})")
        if not (
            data.dtype == bool
            or np.issubdtype(data.dtype, np.integer)
            or np.issubdtype(data.dtype, np.floating)
        ):
            raise ValueError(f"grey values must be numbers, got dtype {data.dtype}")
        if np.issubdtype(data.dtype, np.floating) and not np.isfinite(data).all():
            raise ValueError("the image holds NaN or infinite values")
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "voxel_size_mm", voxel_triple(self.voxel_size_mm))
        origin = tuple(float(v) for v in self.origin_mm)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(
                f"origin_mm must be three finite numbers (z y x), got {self.origin_mm}"
            )
        object.__setattr__(self, "origin_mm", origin)

    @property
    def is_2d(self) -> bool:
        """True for a single image (one slice)."""
        return self.data.shape[0] == 1

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(Z, Y, X)``."""
        return tuple(int(n) for n in self.data.shape)


SlabReader = Callable[[int, int], np.ndarray]
"""``reader(z0, z1) -> (z1 - z0, Y, X)`` array: slices ``z0 .. z1 - 1`` in the file's own dtype."""


@dataclass(frozen=True, kw_only=True)
class LazyVolume:
    """A volume that stays on disk and is read slab by slab (whole z-slices), in its own dtype.

    What a big scan is opened as (:func:`scaffold.io.images.open_volume`): a 1024^3 uint16
    micro-CT is 2 GB on disk and would be 4 GB as float32; the brick-wise analysis reads the
    slices it needs (``slab(z0, z1)``), converts that brick only, and lets it go.

    Attributes
    ----------
    shape : (3,) int
        ``(Z, Y, X)`` voxels; a single 2-D image is ``(1, Y, X)``.
    dtype : numpy.dtype
        What :meth:`slab` returns (uint8, uint16, int16 HU, float32, ...): never converted here.
    voxel_size_mm, origin_mm, source, meta
        As in :class:`Volume`.
    reader : callable(z0, z1) -> ndarray
        Reads slices ``z0 .. z1 - 1``. Must be picklable (it travels to Dask workers): keep a
        path and parameters, open the file inside the call.
    """

    shape: tuple[int, int, int]
    dtype: np.dtype
    voxel_size_mm: tuple[float, float, float]
    reader: SlabReader
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"a volume's shape is three positive sizes (z y x), got {self.shape}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "dtype", np.dtype(self.dtype))
        object.__setattr__(self, "voxel_size_mm", voxel_triple(self.voxel_size_mm))
        object.__setattr__(self, "origin_mm", tuple(float(v) for v in self.origin_mm))

    @classmethod
    def from_volume(cls, volume: Volume) -> LazyVolume:
        """An in-memory :class:`Volume` seen as a lazy one (slabs are views of its data)."""
        return cls(
            shape=volume.shape,
            dtype=volume.data.dtype,
            voxel_size_mm=volume.voxel_size_mm,
            origin_mm=volume.origin_mm,
            source=volume.source,
            meta=dict(volume.meta),
            reader=_ArraySlabs(volume.data),
        )

    @property
    def is_2d(self) -> bool:
        """True for a single image (one slice)."""
        return self.shape[0] == 1

    @property
    def nbytes(self) -> int:
        """Bytes of the whole volume in its own dtype."""
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    def slab(self, z0: int, z1: int) -> np.ndarray:
        """Slices ``z0 .. z1 - 1`` as a ``(z1 - z0, Y, X)`` array in :attr:`dtype`.

        Raises
        ------
        ValueError
            A range outside ``0 .. Z``, or a reader that returns the wrong shape or dtype
            (a truncated or inconsistent file), naming the slices.
        """
        z0, z1 = int(z0), int(z1)
        if not 0 <= z0 < z1 <= self.shape[0]:
            raise ValueError(f"slab {z0}..{z1} is outside the volume's slices 0..{self.shape[0]}")
        data = np.asarray(self.reader(z0, z1))
        want = (z1 - z0, *self.shape[1:])
        if data.shape != want:
            raise ValueError(
                f"{self.source}: slices {z0}..{z1 - 1} read as shape {data.shape}, expected {want}"
            )
        if data.dtype != self.dtype:
            data = data.astype(self.dtype)
        return data

    def load(self) -> Volume:
        """The whole volume in memory (for small scans and the whole-volume path)."""
        return Volume(
            data=self.slab(0, self.shape[0]),
            voxel_size_mm=self.voxel_size_mm,
            origin_mm=self.origin_mm,
            source=self.source,
            meta=dict(self.meta),
        )


class _ArraySlabs:
    """Slab reader over an array already in memory (or a NumPy memmap)."""

    def __init__(self, data: np.ndarray):
        self.data = data

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        return self.data[z0:z1]
