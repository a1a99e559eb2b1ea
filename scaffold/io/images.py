"""Reading CT images: TIFF, PNG/BMP/JPEG series, DICOM, NRRD, NIfTI, NumPy -> (Lazy)Volume.

:func:`open_volume` takes a file, a folder of slices or a glob pattern (``'scan/*.png'``) and
returns a :class:`~scaffold.imaging.volume.LazyVolume`: the header is read, the pixels stay on
disk in their own dtype (uint8, uint16, int16 HU, ...) and are read slab by slab (whole
z-slices) when asked for. :func:`load_volume` is ``open_volume(...).load()``, the whole volume in
memory. Readers are a registry keyed by file extension (:data:`READERS`).

How each kind is read lazily:

- multi-page TIFF: memory-mapped where the stack is uncompressed and contiguous, else page by
  page (LZW, deflate, zstd, ... through ``imagecodecs``); a folder or glob of TIFF, PNG, BMP or
  JPEG slices: one file per slice;
- DICOM: a series of files (headers read without pixels, pixels per slice) or an enhanced
  multi-frame file (per frame), rescaled per slab (:mod:`scaffold.io.dicom`);
- NRRD: raw data memory-mapped at its offset, gzip/bzip2 data decompressed as a stream;
  NIfTI (``.nii``, ``.nii.gz``, needs nibabel: ``pip install 'warp-scaffold[nifti]'``) through
  nibabel's array proxy (:mod:`scaffold.io.nrrd_nifti`);
- ``.npy``: memory-mapped; ``.npz``: the array read whole on each slab (zip members cannot be
  sliced).

Voxel size: from the file's metadata where the format has it (DICOM ``PixelSpacing`` and slice
positions or an enhanced file's functional groups, ImageJ TIFF calibration, NRRD spacings or
space directions, NIfTI pixdim, a SkyScan/NRecon log's ``Pixel Size (um)``, ``voxel_size_mm`` in
an ``.npz``); ``voxel_size=`` overrides it. Where a format carries no voxel size (PNG, plain
TIFF, ``.npy``), it must be given: a made-up default would make every length in the report
silently wrong. A TIFF stack with an x/y pixel size but no slice spacing takes z = x with a
warning and ``meta['z_spacing']``.

Orientation: volumes are indexed ``[z, y, x]`` in the file's own axis order. NRRD space
directions and NIfTI affines are obeyed by reversing (never permuting) axes, so that increasing
index means increasing coordinate in the LPS patient frame (DICOM's: x toward the patient's
left, y posterior, z superior); a NRRD without an anatomical space keeps its directions' own
signs, a NIfTI without qform/sform its storage order. ``meta['orientation']`` says what was done.
DICOM slices are ordered by position along the slice normal (rows and columns as stored).

Slices in a folder or glob are sorted by name with numbers compared as numbers (``slice2``
before ``slice10``); a numbered series with a number missing, or slices of different sizes, are
refused (naming them), as are DICOM slices that are unevenly spaced or differ in orientation.
A SkyScan/NRecon reconstruction folder (``*_rec*.bmp`` slices beside ``*_rec.log``) is read as
its reconstructed slices, ignoring the ``_spr`` preview and the log, CSV and text files.
"""

from __future__ import annotations

import glob as globlib
import os
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np

from scaffold.imaging.volume import LazyVolume, Volume, voxel_triple
from scaffold.io.dicom import open_dicom
from scaffold.io.nrrd_nifti import open_nifti, open_nrrd
from scaffold.io.slabs import Opened, check_length, grey2d, native
from scaffold.io.tiff import Z_ASSUMED, open_tiff

IMAGE_EXTENSIONS = (".png", ".bmp", ".jpg", ".jpeg")
TIFF_EXTENSIONS = (".tif", ".tiff")
DICOM_EXTENSIONS = (".dcm", ".dicom", ".ima")
SKYSCAN_SIDECARS = (".log", ".csv", ".txt")
"""Files of a SkyScan/NRecon reconstruction folder that are not slices."""


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _names(items, limit: int = 5) -> str:
    items = list(items)
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f" and {len(items) - limit} more" if len(items) > limit else "")


# --- PNG / BMP / JPEG ---


def _picture_header(path: Path) -> tuple[tuple[int, int], str]:
    """``((Y, X), PIL mode)`` of a PNG/BMP/JPEG without decoding it."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return (int(im.size[1]), int(im.size[0])), str(im.mode)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ValueError(f"{path}: not a readable image ({type(exc).__name__}: {exc})") from None


class PictureSlabs:
    """The one slice of a PNG/BMP/JPEG file, as a grey image (RGB(A) -> luma)."""

    def __init__(self, path):
        self.path = os.path.abspath(path)  # workers may run elsewhere

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        import imageio.v3 as iio

        try:
            raw = Path(self.path).read_bytes()  # imageio would leave the file open on a bad image
        except OSError as exc:
            raise ValueError(f"{self.path}: cannot read ({exc})") from None
        try:
            img = iio.imread(raw, extension=Path(self.path).suffix.lower())
        except Exception as exc:  # imageio raises many types for a bad file
            raise ValueError(
                f"{self.path}: not a readable image ({type(exc).__name__}: {exc})"
            ) from None
        return grey2d(np.asarray(img), self.path)[np.newaxis]


def _open_picture(path: Path) -> Opened:
    (ny, nx), _ = _picture_header(path)
    reader = PictureSlabs(path)
    dtype = reader(0, 1).dtype  # one 2-D image: decoding it is the only sure way to its dtype
    return Opened((1, ny, nx), dtype, reader, None, {"format": path.suffix.lower().lstrip(".")})


# --- NumPy ---


def _npy_header(fh) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran order, dtype) from a ``.npy`` header; ``fh`` left at the data."""
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        return fmt.read_array_header_1_0(fh)
    return fmt.read_array_header_2_0(fh)


def _shape3(shape, path) -> tuple[int, int, int]:
    if len(shape) == 2:
        return (1, int(shape[0]), int(shape[1]))
    if len(shape) == 3:
        return tuple(int(n) for n in shape)
    raise ValueError(
        f"{path}: a volume is a 2-D image or a 3-D stack [z, y, x], got {len(shape)} dimensions "
        f"(shape {tuple(shape)})"
    )


def _check_numeric(dtype, path):
    dtype = np.dtype(dtype)
    if not (
        dtype.kind == "b" or np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)
    ):
        raise ValueError(f"{path}: grey values must be numbers, got dtype {dtype}")


class NpySlabs:
    """Slices of a ``.npy`` file through ``np.load(mmap_mode='r')``."""

    def __init__(self, path):
        self.path = os.path.abspath(path)  # workers may run elsewhere

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        try:
            mm = np.load(self.path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{self.path}: not a readable .npy file ({exc})") from None
        if mm.ndim == 2:
            mm = mm[np.newaxis]
        out = np.array(mm[z0:z1], dtype=native(mm.dtype))
        del mm
        return out


def _open_npy(path: Path) -> Opened:
    try:
        with open(path, "rb") as fh:
            shape, _, dtype = _npy_header(fh)
            offset = fh.tell()
    except (ValueError, OSError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable .npy file ({exc})") from None
    _check_numeric(dtype, path)
    shape3 = _shape3(shape, path)
    check_length(path, offset, int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    return Opened(shape3, native(dtype), NpySlabs(path), None, {"format": "npy"})


class NpzSlabs:
    """Slices of one array of an ``.npz`` file (the array is read whole on each call)."""

    def __init__(self, path, key: str):
        self.path = os.path.abspath(path)  # workers may run elsewhere
        self.key = key

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        try:
            with np.load(self.path, allow_pickle=False) as npz:
                data = npz[self.key]
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{self.path}: not a readable .npz file ({exc})") from None
        if data.ndim == 2:
            data = data[np.newaxis]
        return data[z0:z1].astype(native(data.dtype), copy=False)


def _open_npz(path: Path) -> Opened:
    try:
        with zipfile.ZipFile(path) as zf:
            headers = {}
            for name in zf.namelist():
                if name.endswith(".npy"):
                    with zf.open(name) as fh:
                        headers[name[:-4]] = _npy_header(fh)
        with np.load(path, allow_pickle=False) as npz:
            small = {
                k: npz[k]
                for k in ("voxel_size_mm", "spacing_mm", "origin_mm")
                if k in headers and int(np.prod(headers[k][0])) <= 16
            }
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from None
    for key in ("data", "image", "volume"):
        if key in headers:
            break
    else:
        big = [k for k, h in headers.items() if len(h[0]) >= 2]
        if len(big) != 1:
            raise ValueError(
                f"{path}: expected an array named 'data', 'image' or 'volume' (or a single image "
                f"array), found {sorted(headers) or 'none'}"
            )
        key = big[0]
    shape, _, dtype = headers[key]
    _check_numeric(dtype, path)
    voxel = None
    for name in ("voxel_size_mm", "spacing_mm"):
        if name in small:
            voxel = voxel_triple(small[name].tolist(), name=f"{path.name}:{name}")
    meta = {"format": "npz"}
    if "origin_mm" in small:
        meta["origin_mm"] = tuple(float(v) for v in small["origin_mm"])
    return Opened(_shape3(shape, path), native(dtype), NpzSlabs(path, key), voxel, meta)


READERS = {
    **{ext: open_tiff for ext in TIFF_EXTENSIONS},
    **{ext: _open_picture for ext in IMAGE_EXTENSIONS},
    ".npy": _open_npy,
    ".npz": _open_npz,
    ".nrrd": open_nrrd,
    ".nhdr": open_nrrd,
    ".nii": open_nifti,
    ".nii.gz": open_nifti,
}
"""File extension -> opener ``path -> Opened`` (DICOM, folders and globs: :func:`open_volume`)."""


def _extension(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def _is_dicom(path: Path) -> bool:
    if path.suffix.lower() in DICOM_EXTENSIONS:
        return True
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


# --- series (folder / glob) ---


class SeriesSlabs:
    """Slices of a series: slice ``k`` is ``readers[k](0, 1)`` (one file per slice)."""

    def __init__(self, readers, dtype):
        self.readers = list(readers)
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        return np.concatenate([self.readers[k](0, 1) for k in range(z0, z1)]).astype(
            self.dtype, copy=False
        )


def _check_numbering(files: list[Path], label: str) -> None:
    """Refuse a numbered series with a number missing (the z spacing would be wrong)."""
    if len(files) < 2:
        return
    if len({re.sub(r"\d+", "#", f.name.lower()) for f in files}) != 1:
        return
    numbers = [[int(t) for t in re.findall(r"\d+", f.name)] for f in files]
    varying = [j for j in range(len(numbers[0])) if len({n[j] for n in numbers}) > 1]
    if not varying:
        return
    j = varying[-1]
    if len(varying) > 1 and any(len({n[i] for n in numbers}) != len(files) for i in varying[:-1]):
        return  # several numbered fields (e.g. two scans in one folder): no single numbering
    values = sorted(n[j] for n in numbers)
    step = min(b - a for a, b in zip(values, values[1:], strict=False))
    if step <= 0:
        return
    expected = range(values[0], values[-1] + 1, step)
    missing = sorted(set(expected) - set(values))
    if missing or len(values) != len(expected):
        first, last = files[0].name, files[-1].name
        what = f"slice number {missing[0]} is" if len(missing) == 1 else "slice numbers are"
        listed = _names(missing) if missing else "numbers off the common step"
        raise ValueError(
            f"{label}: {what} missing from the numbered series {first} .. {last} "
            f"({listed}); the z spacing would be wrong: supply every slice or a contiguous range"
        )


def _refuse_mixed_sizes(names, shapes, label) -> None:
    counts: dict[tuple, int] = {}
    for s in shapes:
        counts[s] = counts.get(s, 0) + 1
    if len(counts) == 1:
        return
    common = max(counts, key=counts.get)
    odd = [f"{n} is {s[0]} x {s[1]}" for n, s in zip(names, shapes, strict=True) if s != common]
    raise ValueError(
        f"{label}: the slices differ in size: most are {common[0]} x {common[1]} (Y x X) but "
        f"{_names(odd)}; a series needs one slice size"
    )


def _skyscan(files: list[Path]):
    """``(slices, log or None, ignored)`` of a SkyScan/NRecon reconstruction, else None.

    The reconstruction is recognised by ``*_rec*`` slices beside SkyScan's other files (the
    ``_spr`` preview, ``.log``, ``.csv``, ``.txt``), or, for a glob matching the slices only,
    by a ``*.log`` beside them that records ``Pixel Size (um)``.
    """
    slice_ext = IMAGE_EXTENSIONS + TIFF_EXTENSIONS
    rec = [
        f
        for f in files
        if f.suffix.lower() in slice_ext
        and "_rec" in f.stem.lower()
        and "_spr" not in f.stem.lower()
    ]
    rest = [f for f in files if f not in rec]
    sidecar = [f for f in rest if f.suffix.lower() in SKYSCAN_SIDECARS or "_spr" in f.stem.lower()]
    if not rec or len(sidecar) != len(rest):
        return None
    logs = [f for f in rest if f.suffix.lower() == ".log"]
    folders = {f.parent for f in rec}
    if not logs and len(folders) == 1:  # a glob of the slices: look beside them
        logs = [f for f in next(iter(folders)).glob("*.log") if f.is_file()]
    logs.sort(key=lambda f: ("_rec" not in f.stem.lower(), f.name))
    for log in logs:
        if _skyscan_pixel_mm(log) is not None:
            return rec, log, rest
    return (rec, None, rest) if rest else None


def _skyscan_pixel_mm(log: Path) -> float | None:
    """The reconstructed voxel size from a SkyScan log's ``Pixel Size (um)=`` line, in mm."""
    try:
        text = log.read_text(encoding="latin-1")
    except OSError:
        return None
    m = re.search(r"^\s*Pixel Size \(um\)\s*=\s*([0-9.eE+-]+)", text, re.MULTILINE)
    if m is None:
        return None
    try:
        um = float(m.group(1))
    except ValueError:
        return None
    return um * 1e-3 if um > 0 else None


def _open_series(files: list[Path], label: str) -> Opened:
    if not files:
        raise ValueError(f"{label}: no image files found")
    sky = _skyscan(files)
    if sky is not None:
        slices, log, ignored = sky
        opened = _open_slices(slices, label)
        meta = {**opened.meta, "format": f"skyscan {opened.meta['format']}"}
        meta["ignored"] = sorted(f.name for f in ignored)
        voxel = opened.voxel
        if log is not None:
            px = _skyscan_pixel_mm(log)
            voxel = (px, px, px)
            meta["skyscan_log"] = log.name
            meta.pop("z_spacing", None)
        return opened._replace(voxel=voxel, meta=meta)
    if all(_is_dicom(f) for f in files):
        return open_dicom(files, label)
    return _open_slices(files, label)


def _open_slices(files: list[Path], label: str) -> Opened:
    exts = {_extension(f) for f in files}
    if len(exts) != 1 or next(iter(exts)) not in READERS or _extension(files[0]) == ".npz":
        kinds = ", ".join(sorted({_extension(f) or "(none)" for f in files}))
        raise ValueError(
            f"{label}: a slice series must be files of one image type "
            f"({', '.join(TIFF_EXTENSIONS + IMAGE_EXTENSIONS)} or DICOM), found {kinds}"
        )
    files = sorted(files, key=_natural_key)
    _check_numbering(files, label)
    ext = _extension(files[0])
    names = [f.name for f in files]
    if ext in IMAGE_EXTENSIONS:
        headers = [_picture_header(f) for f in files]
        _refuse_mixed_sizes(names, [h[0] for h in headers], label)
        readers = [PictureSlabs(f) for f in files]
        first_of_mode = {}
        for k, (_, mode) in enumerate(headers):
            first_of_mode.setdefault(mode, k)
        dtype = np.result_type(*(readers[k](0, 1).dtype for k in first_of_mode.values()))
        voxel, meta = None, {"format": ext.lstrip(".")}
        ny, nx = headers[0][0]
    else:
        opened = [READERS[ext](f) for f in files]
        for f, o in zip(files, opened, strict=True):
            if o.shape[0] != 1:
                raise ValueError(f"{f}: a slice of a series must be one 2-D image, got {o.shape}")
        _refuse_mixed_sizes(names, [o.shape[1:] for o in opened], label)
        readers = [o.reader for o in opened]
        dtype = np.result_type(*{o.dtype for o in opened})
        with_voxel = [o for o in opened if o.voxel is not None]
        voxel = with_voxel[0].voxel if with_voxel else None
        meta = dict((with_voxel or opened)[0].meta)
        ny, nx = opened[0].shape[1:]
    reader = SeriesSlabs(readers, dtype)
    return Opened(
        (len(files), ny, nx), np.dtype(dtype), reader, voxel, {**meta, "slices": len(files)}
    )


def _open(path, voxel_size) -> tuple[LazyVolume, list[str]]:
    text = os.fspath(path)
    p = Path(text)
    if p.is_dir():
        files = [
            f
            for f in p.iterdir()
            if f.is_file() and not f.name.startswith(".") and f.name.upper() != "DICOMDIR"
        ]
        opened = _open_series(files, text)
    elif p.is_file():
        if _is_dicom(p):
            opened = open_dicom([p], text)
        else:
            opener = READERS.get(_extension(p))
            if opener is None:
                raise ValueError(
                    f"{text}: unsupported file type {p.suffix or '(no extension)'!r}; supported: "
                    f"{', '.join(sorted(READERS))}, DICOM, a folder of slices or a glob pattern"
                )
            opened = opener(p)
    elif any(ch in text for ch in "*?["):
        files = [Path(f) for f in globlib.glob(text) if Path(f).is_file()]
        opened = _open_series(files, text)
    else:
        raise ValueError(f"{text}: no such file or folder")
    voxel, meta, notes = opened.voxel, dict(opened.meta), []
    if voxel_size is not None:
        voxel, meta = voxel_triple(voxel_size), {**meta, "voxel_size_from": "caller"}
        meta.pop("z_spacing", None)
    elif voxel is None:
        raise ValueError(
            f"{text}: the file does not record a voxel size; give it with --voxel-size MM "
            "(one value, or z y x)"
        )
    else:
        meta["voxel_size_from"] = "file"
    if meta.get("z_spacing") == Z_ASSUMED:
        if opened.shape[0] > 1:
            notes.append(
                f"{text}: the file records an x/y pixel size but no slice spacing; z is taken "
                f"equal to x ({voxel[2]:.6g} mm); give --voxel-size Z Y X if that is wrong"
            )
        else:
            meta.pop("z_spacing")
    origin = meta.pop("origin_mm", (0.0, 0.0, 0.0))
    lazy = LazyVolume(
        shape=opened.shape,
        dtype=opened.dtype,
        voxel_size_mm=voxel,
        reader=opened.reader,
        origin_mm=origin,
        source=text,
        meta=meta,
    )
    return lazy, notes


def open_volume(
    path: str | os.PathLike, *, voxel_size: float | tuple[float, float, float] | None = None
) -> LazyVolume:
    """Open a CT image (file, folder of slices or glob pattern) without reading its pixels.

    Parameters
    ----------
    path : str or path-like
        A ``.tif/.tiff`` (single or multi-page), ``.png/.bmp/.jpg``, ``.dcm`` (or any DICOM
        file, enhanced multi-frame included), ``.nrrd/.nhdr``, ``.nii/.nii.gz``, ``.npy`` or
        ``.npz`` file; a folder of TIFF, PNG/BMP/JPEG or DICOM slices (a SkyScan/NRecon
        reconstruction folder included); or a glob pattern matching such slices.
    voxel_size : float or (3,) float [mm], optional
        Voxel size (one value, or ``z y x``); overrides the file's metadata.

    Returns
    -------
    LazyVolume
        Shape, dtype (the file's own; DICOM CT rescaled to Hounsfield units: the stored dtype
        where slope is 1 and intercept 0, int16/int32 for integer rescales, else float32),
        voxel size, and a picklable slab reader. Compressed NRRD data is decompressed from the
        start of its stream on each slab; ``.npz`` arrays are read whole on each slab.

    Raises
    ------
    ValueError
        A missing, unreadable, truncated or unsupported file; slices that do not fit together
        (different sizes, a missing slice number, DICOM slices unevenly spaced or differently
        oriented), naming them; or no voxel size from either the file or the caller.

    Warns
    -----
    UserWarning
        A stack whose file records an x/y pixel size but no slice spacing (z is taken equal to
        x, and ``meta['z_spacing']`` says so).
    """
    lazy, notes = _open(path, voxel_size)
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return lazy


def load_volume(
    path: str | os.PathLike, *, voxel_size: float | tuple[float, float, float] | None = None
) -> Volume:
    """Read a CT image (file, folder of slices or glob pattern) as a :class:`Volume`.

    The whole volume in memory: ``open_volume(path, voxel_size=voxel_size).load()``.

    Parameters
    ----------
    path : str or path-like
        As :func:`open_volume`.
    voxel_size : float or (3,) float [mm], optional
        Voxel size (one value, or ``z y x``); overrides the file's metadata.

    Returns
    -------
    Volume
        Grey values ``[z, y, x]`` in the file's dtype (DICOM CT in Hounsfield units:
        raw * slope + intercept).

    Raises
    ------
    ValueError
        As :func:`open_volume`, and an image holding NaN or infinite values.

    Warns
    -----
    UserWarning
        As :func:`open_volume`.
    """
    lazy, notes = _open(path, voxel_size)
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return lazy.load()
