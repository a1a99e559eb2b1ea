"""DICOM: one file, a series of single-frame files, or an enhanced (multi-frame) file, slab by slab.

Headers are read without pixel data (``stop_before_pixels``); pixels are read per slice (per
frame of a multi-frame file) when a slab asks for them. Slices are ordered by their position
along the slice normal (``ImagePositionPatient`` or, in an enhanced file, each frame's
``PlanePositionSequence``) and must be evenly spaced: the tolerance is 1 % of the spacing, with no
absolute floor, so one missing slice of a 1 um series is found as surely as one of a 1 mm series.
Values are rescaled per slice (``raw * RescaleSlope + RescaleIntercept``, Hounsfield units for CT)
into the stored dtype where there is nothing to rescale, int16 (int32 where the stored bits could
overflow int16) where slope and intercept are integers, float32 otherwise.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from scaffold.io.slabs import Opened, rescale, rescaled_dtype

SPACING_TOLERANCE = 0.01
"""Largest deviation of a slice gap from the median gap, as a fraction of the median gap."""

_Z_ASSUMED = "assumed equal to x (not in the file)"


def _names(items, limit: int = 5) -> str:
    items = list(items)
    text = ", ".join(str(i) for i in items[:limit])
    return text + (f" and {len(items) - limit} more" if len(items) > limit else "")


def _header(path: Path):
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        return pydicom.dcmread(path, stop_before_pixels=True)
    except (InvalidDicomError, OSError, EOFError, TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable DICOM file ({exc})") from None


def _raw_type(ds) -> tuple[np.dtype, tuple[int, int]]:
    """Stored dtype and value range (``BitsAllocated``, ``BitsStored``, ``PixelRepresentation``)."""
    allocated = int(ds.get("BitsAllocated", 16) or 16)
    stored = int(ds.get("BitsStored", allocated) or allocated)
    signed = int(ds.get("PixelRepresentation", 0) or 0) == 1
    if allocated == 1:
        return np.dtype(np.uint8), (0, 1)
    size = {8: 1, 16: 2, 32: 4}.get(allocated)
    if size is None:
        raise ValueError(f"DICOM BitsAllocated {allocated} is not supported (1, 8, 16 or 32)")
    dtype = np.dtype(f"{'i' if signed else 'u'}{size}")
    if signed:
        return dtype, (-(2 ** (stored - 1)), 2 ** (stored - 1) - 1)
    return dtype, (0, 2**stored - 1)


def _units(ds) -> str:
    return "HU" if str(ds.get("Modality", "")).upper() == "CT" else "rescaled"


def _slope_intercept(item, fallback=None) -> tuple[float, float]:
    slope = item.get("RescaleSlope") if item is not None else None
    intercept = item.get("RescaleIntercept") if item is not None else None
    if fallback is not None:
        slope = slope if slope not in (None, "") else fallback.get("RescaleSlope")
        intercept = intercept if intercept not in (None, "") else fallback.get("RescaleIntercept")
    return float(slope or 1.0), float(intercept or 0.0)


def _pixel_spacing(item):
    sp = item.get("PixelSpacing") or item.get("ImagerPixelSpacing")
    return tuple(float(v) for v in sp) if sp else None


def _normal(iop) -> np.ndarray:
    r, c = np.asarray(iop[:3], float), np.asarray(iop[3:], float)
    return np.cross(r, c)


def _order(names: list[str], positions, label: str, what: str) -> tuple[np.ndarray, float]:
    """Order by position along the normal and check the gaps are even; (order, spacing mm)."""
    positions = np.asarray(positions, float)
    order = np.argsort(positions, kind="stable")
    pos = positions[order]
    gaps = np.diff(pos)
    mean_gap = (pos[-1] - pos[0]) / (len(pos) - 1)
    dup = gaps <= 1e-3 * mean_gap if mean_gap > 0 else np.ones_like(gaps, dtype=bool)
    if np.any(dup):
        pairs = [f"{names[order[i]]} and {names[order[i + 1]]}" for i in np.flatnonzero(dup)]
        raise ValueError(f"{label}: {what} share a position ({_names(pairs, 3)})")
    dz = float(np.median(gaps))
    bad = np.flatnonzero(np.abs(gaps - dz) > SPACING_TOLERANCE * dz)
    if bad.size:
        pairs = [f"{names[order[i]]} to {names[order[i + 1]]}: {gaps[i]:.6g} mm" for i in bad]
        raise ValueError(
            f"{label}: the DICOM slice spacing is inconsistent (gaps from {gaps.min():.6g} to "
            f"{gaps.max():.6g} mm, most {dz:.6g} mm; {_names(pairs, 3)}); missing or extra "
            "slices? Analyse evenly spaced slices only"
        )
    return order, dz


def _odd_ones(names, values, same) -> tuple[list[str], object]:
    """(names whose value is not ``same`` as the most common one, that common value)."""
    groups: list[tuple[object, list[str]]] = []
    for name, value in zip(names, values, strict=True):
        for ref, members in groups:
            if same(ref, value):
                members.append(name)
                break
        else:
            groups.append((value, [name]))
    groups.sort(key=lambda g: -len(g[1]))
    return [n for _, members in groups[1:] for n in members], groups[0][0]


def _close(a, b, tol: float = 1e-4) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return len(a) == len(b) and bool(
        np.allclose(np.asarray(a, float), np.asarray(b, float), atol=tol, rtol=0)
    )


def _refuse_odd(label, names, values, what, same, shown=str):
    odd, ref = _odd_ones(names, values, same)
    if odd:
        by_name = dict(zip(names, values, strict=True))
        raise ValueError(
            f"{label}: the DICOM slices differ in {what}: most are {shown(ref)}, "
            f"{_names(f'{n} is {shown(by_name[n])}' for n in odd)}; analyse one series at a time"
        )


def open_dicom(files: list[Path], label: str) -> Opened:
    """Open one DICOM file or a series of them (headers only).

    Raises
    ------
    ValueError
        Unreadable files, colour images, slices that differ in size, orientation or pixel
        spacing, or are unevenly spaced along their normal (naming the slices).
    """
    headers = [(Path(f), _header(Path(f))) for f in files]
    for f, ds in headers:
        if int(ds.get("SamplesPerPixel", 1) or 1) != 1:
            raise ValueError(f"{f}: colour DICOM images are not supported (grey values only)")
    if len(headers) == 1:
        f, ds = headers[0]
        frames = int(ds.get("NumberOfFrames", 1) or 1)
        if frames > 1 or "PerFrameFunctionalGroupsSequence" in ds:
            return _open_multiframe(f, ds, frames)
        return _open_single(f, ds)
    multi = [f.name for f, ds in headers if int(ds.get("NumberOfFrames", 1) or 1) > 1]
    if multi:
        raise ValueError(
            f"{label}: a series of multi-frame DICOM files is not supported "
            f"({_names(multi)}); open each multi-frame file on its own"
        )
    return _open_series(headers, label)


def _open_single(f: Path, ds) -> Opened:
    raw_dtype, raw_range = _raw_type(ds)
    slope, intercept = _slope_intercept(ds)
    dtype = rescaled_dtype(raw_dtype, [slope], [intercept], raw_range)
    spacing = _pixel_spacing(ds)
    meta = {"format": "dicom", "slices": 1, "units": _units(ds)}
    voxel = None
    if spacing is not None:
        dz = ds.get("SpacingBetweenSlices") or ds.get("SliceThickness")
        dz = float(dz) if dz not in (None, "") and float(dz) > 0 else spacing[0]
        voxel = (dz, spacing[0], spacing[1])
    shape = (1, int(ds.Rows), int(ds.Columns))
    return Opened(shape, dtype, DicomSlabs([f], [None], [slope], [intercept], dtype), voxel, meta)


def _open_series(headers, label: str) -> Opened:
    names = [f.name for f, _ in headers]
    dss = [ds for _, ds in headers]
    _refuse_odd(
        label,
        names,
        [(int(ds.Rows), int(ds.Columns)) for ds in dss],
        "size",
        lambda a, b: a == b,
        lambda s: f"{s[0]} x {s[1]} (rows x columns)",
    )
    missing = [f.name for f, ds in headers if ds.get("ImagePositionPatient") is None]
    missing += [f.name for f, ds in headers if ds.get("ImageOrientationPatient") is None]
    if missing:
        raise ValueError(
            f"{label}: a DICOM series needs ImagePositionPatient and ImageOrientationPatient on "
            f"every slice to order them and find their spacing; {_names(sorted(set(missing)))} "
            "lack them"
        )
    iops = [tuple(float(v) for v in ds.ImageOrientationPatient) for ds in dss]
    _refuse_odd(label, names, iops, "orientation (ImageOrientationPatient)", _close)
    _refuse_odd(
        label,
        names,
        [_pixel_spacing(ds) for ds in dss],
        "PixelSpacing",
        lambda a, b: _close(a, b, 1e-6),
        lambda s: "none" if s is None else f"{s[0]:.6g} x {s[1]:.6g} mm",
    )
    normal = _normal(iops[0])
    positions = [float(np.dot(np.asarray(ds.ImagePositionPatient, float), normal)) for ds in dss]
    order, dz = _order(names, positions, label, "DICOM slices")
    raw = [_raw_type(ds) for ds in dss]
    if len({r[0] for r in raw}) != 1:
        kinds = sorted({str(r[0]) for r in raw})
        raise ValueError(f"{label}: the DICOM slices differ in stored pixel type ({kinds})")
    lo = min(r[1][0] for r in raw)
    hi = max(r[1][1] for r in raw)
    si = [_slope_intercept(dss[i]) for i in order]
    slopes, intercepts = [s for s, _ in si], [b for _, b in si]
    dtype = rescaled_dtype(raw[0][0], slopes, intercepts, (lo, hi))
    sp = _pixel_spacing(dss[0])
    voxel = None if sp is None else (dz, sp[0], sp[1])
    units = _units(dss[0])
    meta = {"format": "dicom", "slices": len(dss), "units": units}
    shape = (len(dss), int(dss[0].Rows), int(dss[0].Columns))
    files = [headers[i][0] for i in order]
    reader = DicomSlabs(files, [None] * len(files), slopes, intercepts, dtype)
    return Opened(shape, dtype, reader, voxel, meta)


def _group(ds, i: int, sequence: str):
    """Item of functional-group ``sequence`` for frame ``i`` (per-frame first, then shared)."""
    per = ds.get("PerFrameFunctionalGroupsSequence")
    shared = ds.get("SharedFunctionalGroupsSequence")
    for groups in (
        per[i] if per is not None and i < len(per) else None,
        shared[0] if shared else None,
    ):
        if groups is not None:
            seq = groups.get(sequence)
            if seq:
                return seq[0]
    return None


def _open_multiframe(f: Path, ds, frames: int) -> Opened:
    """An enhanced (functional groups) or older multi-frame file: one frame per z-slice."""
    label = str(f)
    measures = [_group(ds, i, "PixelMeasuresSequence") for i in range(frames)]
    planes = [_group(ds, i, "PlanePositionSequence") for i in range(frames)]
    orients = [_group(ds, i, "PlaneOrientationSequence") for i in range(frames)]
    values = [_group(ds, i, "PixelValueTransformationSequence") for i in range(frames)]
    names = [f"frame {i + 1}" for i in range(frames)]
    spacings = [
        (_pixel_spacing(m) if m is not None else None) or _pixel_spacing(ds) for m in measures
    ]
    _refuse_odd(
        label,
        names,
        spacings,
        "PixelSpacing",
        lambda a, b: _close(a, b, 1e-6),
        lambda s: "none" if s is None else f"{s[0]:.6g} x {s[1]:.6g} mm",
    )
    iops = [
        (o.get("ImageOrientationPatient") if o is not None else None)
        or ds.get("ImageOrientationPatient")
        for o in orients
    ]
    iops = [None if v is None else tuple(float(x) for x in v) for v in iops]
    _refuse_odd(label, names, iops, "orientation (ImageOrientationPatient)", _close)
    ipps = [p.get("ImagePositionPatient") if p is not None else None for p in planes]
    meta = {"format": "dicom", "slices": frames, "frames": frames, "units": _units(ds)}
    order = np.arange(frames)
    dz = None
    if frames > 1 and iops[0] is not None and all(p is not None for p in ipps):
        normal = _normal(iops[0])
        positions = [float(np.dot(np.asarray(p, float), normal)) for p in ipps]
        order, dz = _order(names, positions, label, "DICOM frames")
    if dz is None:
        m = measures[0] if measures[0] is not None else ds
        dz = m.get("SpacingBetweenSlices") or m.get("SliceThickness")
        dz = float(dz) if dz not in (None, "") and float(dz) > 0 else None
    sp = spacings[0]
    voxel = None
    if sp is not None:
        if dz is None:
            dz = sp[0]
            if frames > 1:
                meta["z_spacing"] = _Z_ASSUMED
        voxel = (dz, sp[0], sp[1])
    raw_dtype, raw_range = _raw_type(ds)
    si = [_slope_intercept(values[i], ds) for i in order]
    slopes, intercepts = [s for s, _ in si], [b for _, b in si]
    dtype = rescaled_dtype(raw_dtype, slopes, intercepts, raw_range)
    shape = (frames, int(ds.Rows), int(ds.Columns))
    index = [int(i) for i in order] if frames > 1 else [None]
    reader = DicomSlabs([f] * frames, index, slopes, intercepts, dtype)
    return Opened(shape, dtype, reader, voxel, meta)


def _pixels(path: Path, index: int | None) -> np.ndarray:
    """One slice (one frame of a multi-frame file) as stored, decoded."""
    try:
        from pydicom.pixels import pixel_array
    except ImportError:  # pydicom < 3 decodes whole files only
        import pydicom

        arr = pydicom.dcmread(path).pixel_array
        return arr if index is None else arr[index]
    return pixel_array(path, index=index)


class DicomSlabs:
    """Slices of a DICOM series or multi-frame file, each rescaled with its own slope/intercept.

    ``files[k]`` and ``frames[k]`` (None for a single-frame file) give z-slice ``k``.
    """

    def __init__(self, files, frames, slopes, intercepts, dtype):
        self.files = [os.path.abspath(f) for f in files]
        self.frames = list(frames)
        self.slopes = [float(s) for s in slopes]
        self.intercepts = [float(b) for b in intercepts]
        self.dtype = np.dtype(dtype)

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        out = []
        for k in range(z0, z1):
            try:
                raw = np.asarray(_pixels(self.files[k], self.frames[k]))
            except Exception as exc:  # pydicom raises many types for missing/compressed pixels
                where = self.files[k] + (
                    "" if self.frames[k] is None else f" frame {self.frames[k] + 1}"
                )
                raise ValueError(
                    f"{where}: the DICOM pixel data cannot be decoded ({type(exc).__name__}: {exc})"
                ) from None
            if raw.ndim == 3 and raw.shape[0] == 1:
                raw = raw[0]
            out.append(rescale(raw, self.slopes[k], self.intercepts[k], self.dtype))
        return np.stack(out)
