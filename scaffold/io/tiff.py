"""TIFF files (one image, a multi-page stack, ImageJ hyperstacks) opened slab by slab.

An uncompressed, contiguous stack (what ImageJ and most scanners write) is memory-mapped; a
compressed one (LZW, zlib/deflate, zstd, ... decoded by ``imagecodecs``) is read page by page;
a file whose slices are not separate pages (one page with many samples) is read whole. The voxel
size comes from the ImageJ calibration (``unit``, ``spacing``) or the resolution tags in
centimetres; a stack with an x/y resolution but no z spacing gets z = x, and says so
(``meta['z_spacing']``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import unicodedata

import numpy as np

from scaffold.io.slabs import Opened, RawSlabs, check_length, grey2d, native

# lengths in mm per unit, keyed by the unit's NFKC-normalised lower-case name (NFKC maps the
# micro sign U+00B5 to the Greek mu U+03BC)
_UNIT_MM = {
    "mm": 1.0,
    "millimeter": 1.0,
    "millimetre": 1.0,
    "um": 1e-3,
    "\u03bcm": 1e-3,
    "micron": 1e-3,
    "microns": 1e-3,
    "micrometer": 1e-3,
    "micrometre": 1e-3,
    "nm": 1e-6,
    "cm": 10.0,
    "m": 1000.0,
}

Z_ASSUMED = "assumed equal to x (not in the file)"
"""``meta['z_spacing']`` of a stack whose file records an x/y pixel size but no slice spacing."""

# tifffile logs (does not raise) when the chain of pages runs past the end of the file
_TRUNCATION_LOGS = ("invalid page offset", "corrupted", "failed to reshape")


def unit_mm(unit) -> float | None:
    """Millimetres per ``unit`` (``'um'``, ``'µm'``, ``'\\u00B5m'``, ``'micron'``, ...), or None.

    ImageJ writes non-ASCII characters of its metadata escaped (``unit=\\u00B5m``); such
    escapes are decoded first.
    """
    text = re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), str(unit or ""))
    return _UNIT_MM.get(unicodedata.normalize("NFKC", text).strip().lower())


class _LogCatcher(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def _tifffile_errors():
    import tifffile

    catcher = _LogCatcher()
    log = tifffile.logger()
    log.addHandler(catcher)
    try:
        yield catcher.messages
    finally:
        log.removeHandler(catcher)


def _calibration(tif) -> tuple[tuple | None, dict]:
    """(voxel size (z, y, x) mm or None, meta) from ImageJ metadata or resolution tags."""
    ij = tif.imagej_metadata or {}
    page = tif.pages[0]
    xres = page.tags.get("XResolution")
    yres = page.tags.get("YResolution")
    unit_tag = page.tags.get("ResolutionUnit")
    scale = unit_mm(ij.get("unit")) if ij else None
    if scale is None and unit_tag is not None and int(unit_tag.value) == 3:  # centimetre
        scale = 10.0
    if scale is None or xres is None or yres is None:
        return None, {}
    if xres.value[0] == 0 or yres.value[0] == 0:
        return None, {}
    px = xres.value[1] / xres.value[0] * scale
    py = yres.value[1] / yres.value[0] * scale
    if ij and "spacing" in ij:
        return (float(ij["spacing"]) * scale, py, px), {}
    return (px, py, px), {"z_spacing": Z_ASSUMED}


def _squeezed(shape) -> tuple[int, ...]:
    return tuple(n for n in shape if n != 1)


def open_tiff(path) -> Opened:
    """Open a TIFF's first series without reading its pixels.

    Raises
    ------
    ValueError
        Not a TIFF, a truncated one, or one that is not a 2-D image or a stack of slices.
    """
    import tifffile

    try:
        with _tifffile_errors() as errors, tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            shape = tuple(int(n) for n in series.shape)
            dtype = np.dtype(series.dtype)
            byteorder = tif.byteorder
            offset = series.dataoffset
            npages = len(series.pages)
            pages_2d = all(p is not None and p.shape == shape[-2:] for p in series.pages)
            extent = max(
                (
                    int(o) + int(c)
                    for p in series.pages
                    if p is not None
                    for o, c in zip(p.dataoffsets, p.databytecounts, strict=False)
                ),
                default=0,
            )
            shaped = tif.shaped_metadata
            ij_images = (tif.imagej_metadata or {}).get("images")
            rgb = len(shape) == 3 and shape[-1] in (3, 4) and len(tif.pages) == 1
            voxel, meta = _calibration(tif)
    except (tifffile.TiffFileError, ValueError, KeyError, IndexError, OSError) as exc:
        raise ValueError(f"{path}: not a readable TIFF ({exc})") from None
    damage = [m for m in errors if any(t in m for t in _TRUNCATION_LOGS)]
    if damage:
        raise ValueError(f"{path}: the TIFF is truncated or damaged ({damage[0]})")
    written = tuple(int(n) for n in shaped[0].get("shape", ())) if shaped else ()
    if written and _squeezed(written) != _squeezed(shape):
        raise ValueError(
            f"{path}: the TIFF is truncated: it was written as shape {written} but holds {shape}"
        )
    size = os.path.getsize(path)
    if extent > size:
        raise ValueError(
            f"{path}: the TIFF is truncated: its pages' data end at byte {extent} but the file "
            f"has {size}"
        )
    held = int(np.prod(shape[:-2])) if not rgb else 1
    if ij_images is not None and int(ij_images) > held:
        raise ValueError(
            f"{path}: the TIFF is truncated: ImageJ recorded {ij_images} images, the file holds "
            f"{held}"
        )
    if rgb:
        shape3 = (1, *shape[:2])
        reader = WholeTiffSlabs(path, grey=True)
    elif len(shape) == 2:
        shape3 = (1, *shape)
        reader = (
            RawSlabs(path, offset, shape3, dtype.newbyteorder(byteorder))
            if offset is not None
            else WholeTiffSlabs(path)
        )
    elif len(shape) == 3:
        shape3 = shape
        if offset is not None:
            reader = RawSlabs(path, offset, shape3, dtype.newbyteorder(byteorder))
        elif npages == shape[0] and pages_2d:
            reader = TiffPageSlabs(path)
        else:
            reader = WholeTiffSlabs(path)
    else:
        raise ValueError(
            f"{path}: expected a 2-D image or a stack of slices, got shape {shape}; "
            "colour or multi-channel stacks are not supported"
        )
    if offset is not None:
        check_length(path, int(offset), int(np.prod(shape)) * dtype.itemsize)
    meta = {"format": "tiff", **meta}
    out = np.dtype(np.float64) if rgb else native(dtype)  # RGB -> luma
    return Opened(shape3, out, reader, voxel, meta)


class TiffPageSlabs:
    """Slices of a TIFF stack stored one page per slice (compressed pages decoded one by one)."""

    def __init__(self, path):
        self.path = os.path.abspath(path)  # workers may run elsewhere

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        import tifffile

        try:
            with tifffile.TiffFile(self.path) as tif:
                data = tif.asarray(key=slice(z0, z1), series=0, maxworkers=1)
        except (tifffile.TiffFileError, ValueError, KeyError, IndexError, OSError) as exc:
            raise ValueError(f"{self.path}: cannot read pages {z0}..{z1 - 1} ({exc})") from None
        return native_array(data.reshape(z1 - z0, *data.shape[-2:]))


class WholeTiffSlabs:
    """Slices of a TIFF read whole on each call (one page holding all slices, or one RGB image)."""

    def __init__(self, path, *, grey: bool = False):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.grey = grey

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        import tifffile

        try:
            with tifffile.TiffFile(self.path) as tif:
                data = tif.asarray()
        except (tifffile.TiffFileError, ValueError, KeyError, IndexError, OSError) as exc:
            raise ValueError(f"{self.path}: not a readable TIFF ({exc})") from None
        if self.grey:
            return grey2d(data, self.path)[np.newaxis]
        if data.ndim == 2:
            data = data[np.newaxis]
        return native_array(data[z0:z1])


def native_array(data: np.ndarray) -> np.ndarray:
    """``data`` in native byte order (a copy only where needed)."""
    return data.astype(native(data.dtype), copy=False)
