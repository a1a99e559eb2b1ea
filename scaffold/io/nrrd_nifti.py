"""NRRD and NIfTI: gridded volumes with a direction matrix, opened slab by slab and oriented.

Both are oriented by one rule, the one :mod:`scaffold.io.images` states: the array keeps the
file's axis order (its fastest axis is x, the slowest z) and an axis is reversed where its
direction points toward decreasing LPS coordinate (DICOM's patient frame: x toward the patient's
left, y posterior, z superior), so that increasing index means increasing LPS coordinate. A NIfTI
affine is RAS and is converted; a NRRD ``space`` (``left-posterior-superior``,
``right-anterior-superior``, ...) is converted likewise, and a NRRD without an anatomical space
(or a NIfTI without qform/sform) is kept as stored. The rule is recorded in ``meta['orientation']``.

Raw NRRD data is memory-mapped at its data offset; gzip or bzip2 NRRD data is decompressed as a
stream up to the slab asked for (each call starts from the beginning of the stream, so reading a
volume slab by slab decompresses it about ``n_slabs / 2`` times, in memory bounded by one slab);
ASCII NRRD data is parsed whole on each call. NIfTI (``.nii``, ``.nii.gz``) is read through
nibabel's array proxy, which reads only the slices asked for.
"""

from __future__ import annotations

import bz2
import gzip
import os
import zlib
from pathlib import Path

import numpy as np

from scaffold.io.slabs import FlippedSlabs, Opened, RawSlabs, check_length, native, rescaled_dtype

# NRRD type names -> NumPy type characters (NRRD file format specification, "type:")
_NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), "i1"),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    **dict.fromkeys(
        ("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"
    ),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), "i4"),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    **dict.fromkeys(
        (
            "longlong",
            "long long",
            "long long int",
            "signed long long",
            "signed long long int",
            "int64",
            "int64_t",
        ),
        "i8",
    ),
    **dict.fromkeys(
        ("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"), "u8"
    ),
    "float": "f4",
    "double": "f8",
}

# sign that takes each named 3-D NRRD space's (x, y, z) to LPS
_SPACE_TO_LPS = {
    "left-posterior-superior": (1, 1, 1),
    "lps": (1, 1, 1),
    "right-anterior-superior": (-1, -1, 1),
    "ras": (-1, -1, 1),
    "left-anterior-superior": (1, -1, 1),
    "las": (1, -1, 1),
}

ORIENTATION = "index increases with the LPS coordinate (x left, y posterior, z superior)"


def _flips(directions, to_lps) -> tuple[bool, bool, bool]:
    """Which array axes ``(z, y, x)`` to reverse, from the file axes' directions (x, y, z rows)."""
    flips = []
    for d in directions:
        d = np.asarray(d, float) * np.asarray(to_lps, float)
        flips.append(bool(d[int(np.argmax(np.abs(d)))] < 0))
    return tuple(reversed(flips))


def _orientation_meta(flips, frame: str) -> dict:
    names = [a for a, f in zip("zyx", flips, strict=True) if f]
    return {
        "orientation": f"{ORIENTATION}; {frame}; "
        + (f"axes reversed: {', '.join(names)}" if names else "no axis reversed")
    }


def _size3(sizes, path) -> tuple[int, int, int]:
    sizes = [int(n) for n in sizes]
    if len(sizes) == 2:
        return (1, sizes[1], sizes[0])
    if len(sizes) == 3:
        return (sizes[2], sizes[1], sizes[0])
    raise ValueError(
        f"{path}: expected a 2-D image or a 3-D volume, got {len(sizes)} axes of sizes {sizes}; "
        "multi-component or time series files are not supported"
    )


def open_nrrd(path) -> Opened:
    """Open a NRRD (``.nrrd`` with the data attached, or ``.nhdr`` with a data file).

    Raises
    ------
    ValueError
        An unreadable header, an unsupported type or encoding, or truncated raw data.
    """
    try:
        import nrrd
    except ImportError:
        raise ValueError(
            f"{path}: reading NRRD needs the pynrrd package (pip install pynrrd)"
        ) from None
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            header = nrrd.read_header(fh)
            start = fh.tell()
    except Exception as exc:  # pynrrd raises NRRDError, ValueError, StopIteration, ...
        raise ValueError(f"{path}: not a readable NRRD file ({exc})") from None
    kind = header.get("type")
    if kind not in _NRRD_TYPES:
        raise ValueError(
            f"{path}: NRRD type {kind!r} is not supported (integer, float or double data)"
        )
    encoding = str(header.get("encoding", "raw")).lower()
    char = _NRRD_TYPES[kind]
    endian = {"big": ">", "little": "<"}.get(str(header.get("endian", "little")), "<")
    dtype = np.dtype(
        char if char.endswith("1") or encoding in ("ascii", "text", "txt") else endian + char
    )
    shape = _size3(header["sizes"], path)
    datafile = header.get("data file", header.get("datafile"))
    if datafile is not None:
        if isinstance(datafile, (list, tuple)) or "%" in str(datafile) or " " in str(datafile):
            raise ValueError(
                f"{path}: NRRD data split over several files ({datafile!r}) is not supported"
            )
        data_path = Path(datafile) if os.path.isabs(datafile) else path.parent / datafile
        start = 0
    else:
        data_path = path
    line_skip = int(header.get("line skip", header.get("lineskip", 0)))
    byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
    if line_skip:
        with open(data_path, "rb") as fh:
            fh.seek(start)
            for _ in range(line_skip):
                fh.readline()
            start = fh.tell()
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if encoding == "raw":
        offset = os.path.getsize(data_path) - nbytes if byte_skip == -1 else start + byte_skip
        check_length(data_path, offset, nbytes)
        reader = RawSlabs(data_path, offset, shape, dtype)
    elif encoding in ("gzip", "gz", "bzip2", "bz2"):
        if byte_skip < 0:
            raise ValueError(f"{path}: byte skip -1 with {encoding} NRRD data is not supported")
        reader = CompressedSlabs(data_path, start, byte_skip, encoding[:2], shape, dtype)
    elif encoding in ("ascii", "text", "txt"):
        reader = AsciiSlabs(data_path, start, shape, dtype)
    else:
        raise ValueError(
            f"{path}: NRRD encoding {encoding!r} is not supported (raw, gzip, bzip2, ascii)"
        )
    voxel, meta = None, {"format": "nrrd"}
    if "space directions" in header:
        dirs = [np.asarray(d, float) for d in header["space directions"]]
        dirs = [d for d in dirs if d.ndim == 1 and np.all(np.isfinite(d))]
        if len(dirs) == len(header["sizes"]) and len(dirs) in (2, 3):
            norms = [float(np.linalg.norm(d)) for d in dirs]
            voxel = tuple(reversed(norms)) if len(norms) == 3 else (1.0, norms[1], norms[0])
            space = str(header.get("space", "")).lower()
            if len(dirs) == 3 and all(d.size == 3 for d in dirs):
                to_lps = _SPACE_TO_LPS.get(space)
                frame = f"space {space!r}" if to_lps else "no anatomical space: directions as given"
                flips = _flips(dirs, to_lps or (1, 1, 1))
                meta.update(_orientation_meta(flips, frame))
                if any(flips):
                    reader = FlippedSlabs(reader, shape[0], flips)
    if "spacings" in header:
        sx = [abs(float(s)) for s in header["spacings"]]  # file (fastest-first) order
        voxel = tuple(reversed(sx[-3:])) if len(sx) >= 3 else (1.0, sx[1], sx[0])
    return Opened(shape, native(dtype), reader, voxel, meta)


class CompressedSlabs:
    """Slices of gzip or bzip2 NRRD data, decompressed as a stream up to the slices asked for."""

    def __init__(self, path, start: int, skip: int, codec: str, shape, dtype):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.start = int(start)
        self.skip = int(skip)
        self.codec = codec
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        plane = self.shape[1] * self.shape[2] * self.dtype.itemsize
        want = (z1 - z0) * plane
        try:
            with open(self.path, "rb") as raw:
                raw.seek(self.start)
                stream = (
                    gzip.GzipFile(fileobj=raw, mode="rb")
                    if self.codec == "gz"
                    else bz2.BZ2File(raw, mode="rb")
                )
                with stream:
                    stream.seek(self.skip + z0 * plane)
                    buf = stream.read(want)
        except (OSError, EOFError, zlib.error) as exc:
            raise ValueError(
                f"{self.path}: the compressed NRRD data is truncated or damaged ({exc})"
            ) from None
        if len(buf) < want:
            raise ValueError(
                f"{self.path}: the compressed NRRD data is truncated: slices {z0}..{z1 - 1} "
                f"need {want} bytes, the stream ends after {len(buf)}"
            )
        data = np.frombuffer(buf, dtype=self.dtype).reshape(z1 - z0, *self.shape[1:])
        return data.astype(native(self.dtype))


class AsciiSlabs:
    """Slices of ASCII NRRD data (the whole text parsed on each call)."""

    def __init__(self, path, start: int, shape, dtype):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.start = int(start)
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        with open(self.path, "rb") as fh:
            fh.seek(self.start)
            words = fh.read().split()
        n = int(np.prod(self.shape))
        if len(words) < n:
            raise ValueError(
                f"{self.path}: the NRRD text data is truncated ({len(words)} of {n} values)"
            )
        return np.array(words[:n], dtype=float).astype(self.dtype).reshape(self.shape)[z0:z1]


def _gzip_complete(path) -> bool:
    """Whether a gzip file decompresses to its end (read through; for error messages only)."""
    try:
        with gzip.open(path, "rb") as fh:
            while fh.read(1 << 20):
                pass
    except (OSError, EOFError, zlib.error):
        return False
    return True


# NIfTI spatial units (nibabel's names) -> mm
_NIFTI_UNITS = {"mm": 1.0, "micron": 1e-3, "meter": 1000.0}


def open_nifti(path) -> Opened:
    """Open a NIfTI-1/2 file (``.nii``, ``.nii.gz``) through nibabel, without reading its data.

    Raises
    ------
    ValueError
        nibabel missing, an unreadable or truncated file, or one that is not a 2-D or 3-D
        scalar image.
    """
    try:
        import nibabel
    except ImportError:
        raise ValueError(
            f"{path}: reading NIfTI needs nibabel (pip install 'warp-scaffold[nifti]')"
        ) from None
    try:
        img = nibabel.load(os.fspath(path))
        header = img.header
        shape_xyz = tuple(int(n) for n in img.shape)
        raw_dtype = np.dtype(img.get_data_dtype())
        zooms = [float(z) for z in header.get_zooms()]
        space_unit = header.get_xyzt_units()[0]
        coded = int(header["qform_code"]) > 0 or int(header["sform_code"]) > 0
        affine = np.asarray(img.affine, float)
        slope, inter = float(img.dataobj.slope), float(img.dataobj.inter)
        offset = int(img.dataobj.offset)
    except Exception as exc:  # nibabel raises ImageFileError, ValueError, OSError, ...
        if str(path).lower().endswith(".gz") and not _gzip_complete(path):
            raise ValueError(
                f"{path}: the file is truncated (its gzip stream ends early)"
            ) from None
        raise ValueError(f"{path}: not a readable NIfTI file ({exc})") from None
    if raw_dtype.fields is not None or not (
        np.issubdtype(raw_dtype, np.integer) or np.issubdtype(raw_dtype, np.floating)
    ):
        raise ValueError(f"{path}: NIfTI data of type {raw_dtype} is not supported (grey values)")
    while len(shape_xyz) > 3 and shape_xyz[-1] == 1:
        shape_xyz = shape_xyz[:-1]
    shape = _size3(shape_xyz, path)
    if not str(path).lower().endswith(".gz"):
        check_length(path, offset, int(np.prod(shape_xyz)) * raw_dtype.itemsize)
    dtype = rescaled_dtype(raw_dtype, [slope], [inter])
    reader = NiftiSlabs(path, len(shape_xyz), len(img.shape), dtype)
    scale = _NIFTI_UNITS.get(space_unit, 1.0)
    meta = {"format": "nifti"}
    if space_unit not in _NIFTI_UNITS:
        meta["spatial_unit"] = f"{space_unit} (taken as mm)"
    if len(shape_xyz) == 2:
        voxel = (1.0, zooms[1] * scale, zooms[0] * scale)
    else:
        voxel = (zooms[2] * scale, zooms[1] * scale, zooms[0] * scale)
    if coded and len(shape_xyz) == 3:
        flips = _flips(affine[:3, :3].T, (-1, -1, 1))  # columns are the voxel axes, in RAS
        meta.update(_orientation_meta(flips, "NIfTI affine (RAS) converted to LPS"))
        if any(flips):
            reader = FlippedSlabs(reader, shape[0], flips)
    elif len(shape_xyz) == 3:
        meta["orientation"] = "kept as stored (the file has no qform or sform)"
    return Opened(shape, dtype, reader, voxel, meta)


class NiftiSlabs:
    """Slices ``[z0:z1]`` of a NIfTI image (nibabel reads only those), as ``(z, y, x)``."""

    def __init__(self, path, ndim: int, stored_ndim: int, dtype):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.ndim = int(ndim)
        self.stored_ndim = int(stored_ndim)
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        import nibabel

        try:
            proxy = nibabel.load(self.path).dataobj
            if self.ndim == 2:
                key = (slice(None), slice(None)) + (0,) * (self.stored_ndim - 2)
                data = np.asarray(proxy[key])[:, :, np.newaxis]
            else:
                key = (slice(None), slice(None), slice(z0, z1)) + (0,) * (self.stored_ndim - 3)
                data = np.asarray(proxy[key])
        except (OSError, EOFError, ValueError, zlib.error) as exc:
            raise ValueError(
                f"{self.path}: the NIfTI data is truncated or damaged ({exc})"
            ) from None
        return np.ascontiguousarray(data.transpose(2, 1, 0)).astype(self.dtype, copy=False)


_NRRD_WRITE_TYPES = {
    "uint8": "uint8", "int8": "int8", "uint16": "uint16", "int16": "int16",
    "uint32": "uint32", "int32": "int32", "float32": "float", "float64": "double",
}  # fmt: skip


def write_raw_nrrd(path, volume, *, slab_bytes: float = 2.5e8) -> None:
    """Write a (lazy) volume as a raw little-endian NRRD, slab by slab (never whole in memory).

    The header carries ``spacings`` (x y z, mm) and no space directions, so reading it back
    gives the same ``[z, y, x]`` array and voxel size.

    Parameters
    ----------
    path : path-like
    volume : LazyVolume
    slab_bytes : float [bytes]
        How much is read and written at a time.
    """
    dtype = np.dtype(volume.dtype)
    if dtype.name not in _NRRD_WRITE_TYPES:
        raise ValueError(f"cannot write {dtype} as NRRD; allowed: {', '.join(_NRRD_WRITE_TYPES)}")
    nz, ny, nx = volume.shape
    hz, hy, hx = volume.voxel_size_mm
    header = (
        "NRRD0004\n"
        f"type: {_NRRD_WRITE_TYPES[dtype.name]}\n"
        "dimension: 3\n"
        f"sizes: {nx} {ny} {nz}\n"
        f"spacings: {hx!r} {hy!r} {hz!r}\n"
        "encoding: raw\n"
        "endian: little\n\n"
    )
    step = max(1, int(slab_bytes // max(1, ny * nx * dtype.itemsize)))
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        for z in range(0, nz, step):
            f.write(
                np.ascontiguousarray(volume.slab(z, min(z + step, nz)), dtype.newbyteorder("<"))
            )
