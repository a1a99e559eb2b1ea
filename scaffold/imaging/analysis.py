"""The whole analysis of one CT volume, as ``scaffold analyze`` runs it (compute only, no files).

:func:`analyze` segments the volume, runs every measure that applies (3-D measures are skipped,
with the reason, for a single 2-D image) and returns an :class:`Analysis`: the JSON-ready report
(every parameter used, every value, lengths in mm) and the arrays the figures and the porosity
map file are made from.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from scaffold.imaging import morphometry as morph
from scaffold.imaging.porosity_map import PorosityMap
from scaffold.imaging.volume import LazyVolume, Volume


@dataclass(frozen=True, kw_only=True)
class AnalysisOptions:
    """What to measure and how (the command's options).

    Attributes
    ----------
    threshold : {'otsu', 'gradient'}, 'multi-otsu:K' or float
    smooth_sigma : float
        Gaussian smoothing before segmentation [voxels].
    invert : bool
        Bone is the dark phase.
    window_mm : float or (3,) float [mm], optional
        Moving window of the porosity map; None = no map.
    map_stride : int
        The map keeps every ``map_stride``-th voxel along each axis (1 = every voxel; a big
        scan's map at its window's scale needs far fewer points than the scan has voxels).
    glcm_levels : int
        Grey levels the image is quantised to for the GLCM.
    glcm_distances : tuple of int [pixels]
    glcm_angles : tuple of float [degrees]
    quantize_levels : int
        ``l`` of Ahsan et al. (quantised image and profiles).
    bezier_points : int
        ``s``, initial points of a Bezier segment.
    bezier_mse : float
        ``E_thr`` [level^2].
    slice_index : int, optional
        The slice shown and profiled (default: the middle one).
    thickness : bool
        Run local thickness (Tb.Th, Tb.Sp, pore sizes).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    """

    threshold: str | float = "otsu"
    smooth_sigma: float = 0.0
    invert: bool = False
    window_mm: float | tuple[float, float, float] | None = None
    map_stride: int = 1
    glcm_levels: int = 8
    glcm_distances: tuple = (1,)
    glcm_angles: tuple = (0.0, 45.0, 90.0, 135.0)
    quantize_levels: int = 8
    bezier_points: int = 4
    bezier_mse: float = 0.01
    slice_index: int | None = None
    thickness: bool = True
    device: str = "cpu"

    def __post_init__(self):
        from scaffold.imaging.segment import parse_threshold
        from scaffold.imaging.volume import voxel_triple

        parse_threshold(self.threshold)
        if not (math.isfinite(float(self.smooth_sigma)) and float(self.smooth_sigma) >= 0):
            raise ValueError(f"--smooth must be >= 0 voxels, got {self.smooth_sigma}")
        if self.window_mm is not None:
            voxel_triple(self.window_mm, name="--window")
        for name, value, lo, hi in (
            ("--glcm-levels", self.glcm_levels, 2, 256),
            ("--quantize-levels", self.quantize_levels, 2, 256),
            ("--bezier-points", self.bezier_points, 2, 64),
            ("--map-stride", self.map_stride, 1, 4096),
        ):
            if int(value) != value or not lo <= int(value) <= hi:
                raise ValueError(f"{name} must be an integer {lo}..{hi}, got {value}")
        if not self.glcm_distances or any(int(d) != d or d < 1 for d in self.glcm_distances):
            raise ValueError(
                f"--glcm-distances must be integers >= 1 pixel, got {list(self.glcm_distances)}"
            )
        if not self.glcm_angles or not all(math.isfinite(float(a)) for a in self.glcm_angles):
            raise ValueError(f"--glcm-angles must be finite degrees, got {list(self.glcm_angles)}")
        from scaffold.imaging.texture import glcm_offsets

        glcm_offsets(distances=tuple(self.glcm_distances), angles=tuple(self.glcm_angles))
        if not (math.isfinite(float(self.bezier_mse)) and float(self.bezier_mse) > 0):
            raise ValueError(f"--bezier-mse (E_thr) must be > 0, got {self.bezier_mse}")


@dataclass(frozen=True, kw_only=True)
class Analysis:
    """Result of :func:`analyze`.

    A big scan is never held whole: the result keeps the measures, the shown slice and the
    porosity maps (when asked for), not the volume's masks.

    Attributes
    ----------
    report : dict
        JSON-ready (NaN replaced by None).
    volume : LazyVolume
        The analysed (cropped) volume, as opened.
    slice_index : int
        The slice shown and profiled.
    slice_grey : (Y, X) array
        Its grey values (the file's dtype).
    slice_mask, slice_roi : (Y, X) bool
        Its bone (inside the ROI) and its region of interest.
    quantized : (Y, X) int32
        The shown slice quantised to ``quantize_levels``.
    profiles : dict
        ``{'x': (profile, BezierFit), 'y': (profile, BezierFit)}``.
    slice_thickness_mm, slice_spacing_mm : (Y, X) float32 or None
        Local thickness of bone and of the pores on the shown slice (0 elsewhere).
    porosity_map, porosity_slices : PorosityMap or None
        3-D window and in-plane (per-slice) window maps.
    """

    report: dict
    volume: LazyVolume
    slice_index: int
    slice_grey: np.ndarray
    slice_mask: np.ndarray
    slice_roi: np.ndarray
    quantized: np.ndarray
    profiles: dict
    slice_thickness_mm: np.ndarray | None = None
    slice_spacing_mm: np.ndarray | None = None
    porosity_map: PorosityMap | None = None
    porosity_slices: PorosityMap | None = None


SKIP_2D = {
    "tb_th_mm": "Tb.Th (local thickness by inscribed spheres)",
    "tb_sp_mm": "Tb.Sp (local thickness of the pores)",
    "tb_n_per_mm": "Tb.N = 1/(Tb.Th + Tb.Sp)",
    "bs_bv_per_mm": "BS/BV (marching-cubes surface)",
    "euler_number": "Euler characteristic (26-connected bone)",
    "conn_d_per_mm3": "Conn.D (from the Euler characteristic)",
    "da": "degree of anisotropy (3-D MIL fabric tensor)",
    "pore_size_mm": "pore-size distribution (local thickness of pores)",
    "pore_interconnectivity": "pore interconnectivity (3-D connected pore space)",
    "bone_components": "26-connected bone components",
}
"""Measures that need a 3-D volume -> what they are (listed as skipped for 2-D input)."""


def crop_box(volume, box):
    """The sub-volume ``[z0:z1, y0:y1, x0:x1]`` (voxel indices, half-open), origin moved.

    Takes and returns a :class:`Volume` or a :class:`LazyVolume` (read lazily, cropped slab by
    slab).
    """
    try:
        b = [int(v) for v in box]
    except (TypeError, ValueError):
        raise ValueError(f"--roi-box takes six integers Z0 Z1 Y0 Y1 X0 X1, got {box!r}") from None
    if len(b) != 6:
        raise ValueError(f"--roi-box takes six integers Z0 Z1 Y0 Y1 X0 X1, got {len(b)}")
    sl = []
    for axis, (lo, hi) in enumerate(zip(b[0::2], b[1::2], strict=True)):
        n = volume.shape[axis]
        if not 0 <= lo < hi <= n:
            raise ValueError(
                f"--roi-box {'zyx'[axis]} range {lo}..{hi} is outside the image's 0..{n} "
                "(half-open voxel indices, start < stop)"
            )
        sl.append(slice(lo, hi))
    origin = tuple(
        o + s.start * h for o, s, h in zip(volume.origin_mm, sl, volume.voxel_size_mm, strict=True)
    )
    meta = {**volume.meta, "roi_box": b}
    if isinstance(volume, LazyVolume):
        return LazyVolume(
            shape=tuple(s.stop - s.start for s in sl),
            dtype=volume.dtype,
            voxel_size_mm=volume.voxel_size_mm,
            origin_mm=origin,
            source=volume.source,
            meta=meta,
            reader=_CroppedSlabs(volume, sl[0].start, sl[1], sl[2]),
        )
    return Volume(
        data=volume.data[tuple(sl)],
        voxel_size_mm=volume.voxel_size_mm,
        origin_mm=origin,
        source=volume.source,
        meta=meta,
    )


class _CroppedSlabs:
    """Slab reader of a box cut out of a lazy volume."""

    def __init__(self, volume: LazyVolume, z0: int, ys: slice, xs: slice):
        self.volume, self.z0, self.ys, self.xs = volume, z0, ys, xs

    def __call__(self, z0: int, z1: int) -> np.ndarray:
        return self.volume.slab(self.z0 + z0, self.z0 + z1)[:, self.ys, self.xs]


def crop_to_mask(volume, roi):
    """Crop ``volume`` to the bounding box of ``roi`` (nonzero = analysed); both returned.

    ``roi`` is an array, a :class:`Volume` or a :class:`LazyVolume` of the image's shape; a
    lazy one is scanned slab by slab for its box.
    """
    src = _roi_source(roi, volume.shape)
    nz = volume.shape[0]
    step = max(1, int(2e8 // max(1, volume.shape[1] * volume.shape[2])))
    lo = np.array([nz, volume.shape[1], volume.shape[2]])
    hi = np.array([-1, -1, -1])
    for z in range(0, nz, step):
        part = src.slab(z, min(z + step, nz)) != 0
        if part.any():
            zs = np.flatnonzero(part.any(axis=(1, 2)))
            ys = np.flatnonzero(part.any(axis=(0, 2)))
            xs = np.flatnonzero(part.any(axis=(0, 1)))
            lo = np.minimum(lo, [z + zs[0], ys[0], xs[0]])
            hi = np.maximum(hi, [z + zs[-1], ys[-1], xs[-1]])
    if hi[0] < 0:
        raise ValueError("the ROI mask is empty (no nonzero voxel)")
    box = [int(v) for pair in zip(lo, hi + 1, strict=True) for v in pair]
    cropped = crop_box(volume, box)
    return cropped, crop_box(src, box)


def _clean(obj):
    """NaN/inf -> None, NumPy -> Python, recursively (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _versions() -> dict:
    import platform

    import scipy
    import skimage

    from scaffold import __version__
    from scaffold.runtime.device import warp

    return {
        "warp-scaffold": __version__,
        "warp": warp().config.version,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "scikit-image": skimage.__version__,
        "python": platform.python_version(),
    }


DEFAULT_MEMORY_FRACTION = 0.25

MEASURE_THREADS = 4
"""Most measure bricks processed at once on this machine (one thread each, up to one per
core; they share the memory budget). Their NumPy, SciPy and Warp work releases the GIL."""

MIN_THREAD_SLICES = 16
"""A volume is split into bricks for the measure threads only when each gets this many
slices."""
"""Share of the available memory the brick plan uses when no ``max_memory`` is given."""


def _as_lazy(volume) -> LazyVolume:
    if isinstance(volume, LazyVolume):
        return volume
    if isinstance(volume, Volume):
        return LazyVolume.from_volume(volume)
    raise TypeError(f"analyze takes a Volume or a LazyVolume, got {type(volume).__name__}")


def _roi_source(roi, shape) -> LazyVolume | None:
    if roi is None:
        return None
    if isinstance(roi, (Volume, LazyVolume)):
        src = _as_lazy(roi)
    else:
        arr = np.asarray(roi)
        if arr.ndim == 2:
            arr = arr[np.newaxis]
        src = LazyVolume.from_volume(
            Volume(data=arr.astype(np.uint8) if arr.dtype == bool else arr, voxel_size_mm=1.0)
        )
    if tuple(src.shape) != tuple(shape):
        raise ValueError(f"the ROI mask is {tuple(src.shape)}, the image is {tuple(shape)}")
    return src


def _threshold(opt, inp, bricks, parts, client):
    """(method, threshold, grey range, histogram (counts, edges) or None) from the bricks'
    statistics: the whole volume's threshold (:func:`segment.threshold_from_histogram`)."""
    from scaffold.imaging import bricks as bk
    from scaffold.imaging.segment import (
        HISTOGRAM_BINS,
        check_threshold,
        parse_threshold,
        threshold_from_histogram,
        threshold_histogram,
    )

    lo = min(p.smooth_min for p in parts)
    hi = max(p.smooth_max for p in parts)
    method = check_threshold(
        opt.threshold, dtype=inp.volume.dtype, value_range=(lo, hi), invert=opt.invert
    )
    _, choose = parse_threshold(opt.threshold)
    hist = None
    if method not in ("number", "gradient") or inp.volume.meta.get("units") == "HU":
        lo32, hi32 = np.float32(lo), np.float32(hi)
        if all(p.uniques is not None for p in parts):
            vals = np.concatenate([p.uniques[0] for p in parts])
            cnts = np.concatenate([p.uniques[1] for p in parts])
            counts, edges = np.histogram(
                vals, bins=HISTOGRAM_BINS, range=(lo32, hi32), weights=cnts
            )
        else:
            counts = sum(
                bk.run_tasks(
                    bk.histogram_brick, bricks, client=client, inp=inp, lo=lo32, hi=hi32,
                    bins=HISTOGRAM_BINS,
                )
            )  # fmt: skip
            edges = threshold_histogram(np.zeros(0, np.float32), value_range=(lo32, hi32))[1]
        hist = (np.asarray(counts).astype(np.int64), edges)
    if method == "number":
        return method, choose(None, None), (lo, hi), hist
    if method == "gradient":
        if len(bricks) > 1:
            raise ValueError(
                "--threshold gradient needs the whole volume in memory at once; this scan is "
                f"analysed in {len(bricks)} bricks: use otsu, multi-otsu:K or a grey value, or "
                "a larger --max-memory"
            )
        img, _ = inp.grey(0, inp.volume.shape[0])
        roi = None if inp.roi is None else inp.roi_slab(0, inp.volume.shape[0])
        return method, choose(img, roi), (lo, hi), hist
    return method, threshold_from_histogram(method, *hist), (lo, hi), hist


def analyze(
    volume,
    options: AnalysisOptions | None = None,
    *,
    roi=None,
    max_memory: float | None = None,
    client=None,
    progress=None,
    brick_slices: int | None = None,
    on_plan=None,
) -> Analysis:
    """Segment and measure a scan brick by brick, with the whole volume's answers.

    Parameters
    ----------
    volume : Volume or LazyVolume
        In memory, or opened lazily (:func:`scaffold.io.images.open_volume`): a big scan is
        read slab by slab and never held whole.
    options : AnalysisOptions, optional
    roi : (Z, Y, X) bool array, Volume or LazyVolume, optional
        Analysed voxels (nonzero; default all).
    max_memory : float [bytes], optional
        Working-memory budget of one brick (default a quarter of the available memory); the
        scan is cut into z-bricks that fit (report key ``bricks``). A budget too small for one
        slice and its halos is refused with the numbers.
    client : dask.distributed.Client, optional
        Run the bricks as tasks on this Dask cluster.
    progress : callable(stage: str, done: int, total: int), optional
        Called as each stage starts (``done = 0``) and as its bricks finish.
    brick_slices : int, optional
        Force bricks of this many core slices whatever the budget (tests, tuning).
    on_plan : callable(dict), optional
        Called once before any brick is read, with the plan: ``bricks``, ``slices_per_brick``,
        ``halo_slices``, ``max_memory_gb`` and ``volume_gb`` (the scan in its own dtype).

    Returns
    -------
    Analysis

    Raises
    ------
    ValueError
        Bad options, an empty or all-bone segmentation, a budget too small.
    """
    import warnings

    from scaffold.imaging import bricks as bk
    from scaffold.imaging import thickness as th
    from scaffold.imaging.porosity_map import window_half_widths
    from scaffold.imaging.profiles import fit_bezier, mean_profiles, quantize
    from scaffold.imaging.segment import hu_threshold_note, parse_threshold
    from scaffold.imaging.texture import merge_glcm_features
    from scaffold.runtime.device import available_memory_bytes, resolve_device

    opt = options or AnalysisOptions()
    tell = progress or (lambda stage, done, total: None)
    device = resolve_device(opt.device)
    lazy = _as_lazy(volume)
    roi_src = _roi_source(roi, lazy.shape)
    vox = lazy.voxel_size_mm
    nz = lazy.shape[0]
    k = nz // 2 if opt.slice_index is None else int(opt.slice_index)
    if not 0 <= k < nz:
        raise ValueError(f"--slice {k} is outside the volume's 0..{nz - 1}")
    budget = (
        float(max_memory)
        if max_memory is not None
        else (DEFAULT_MEMORY_FRACTION * available_memory_bytes())
    )
    if not (math.isfinite(budget) and budget > 0):
        raise ValueError(f"--max-memory must be a positive number of GB, got {budget / 1e9:g}")
    three_d = not lazy.is_2d
    map_half = (
        window_half_widths(vox, opt.window_mm, planar=not three_d)
        if opt.window_mm is not None
        else None
    )
    inp = bk.SlabInput(
        volume=lazy,
        roi=roi_src,
        smooth_sigma=float(opt.smooth_sigma),
        threshold=0.0,
        bone_above=not opt.invert,
        grey_range=(0.0, 1.0),
        glcm_levels=int(opt.glcm_levels),
        glcm_distances=tuple(int(d) for d in opt.glcm_distances),
        glcm_angles=tuple(float(a) for a in opt.glcm_angles),
        map_half=map_half,
        device=device,
        map_stride=int(opt.map_stride),
    )
    halo = inp.smooth_reach + max(1, map_half[0] if map_half else 0)
    threads = 1
    if client is None and brick_slices is None:
        threads = max(1, min(os.cpu_count() or 1, MEASURE_THREADS, nz // MIN_THREAD_SLICES))
    bricks = bk.plan_bricks(
        lazy.shape,
        budget_bytes=budget / threads,
        bytes_per_voxel=bk.MEASURE_BYTES_PER_VOXEL,
        halo=halo,
        core_slices=brick_slices,
    )
    if threads > 1 and len(bricks) < threads:  # fits whole: one brick per thread
        bricks = bk.plan_bricks(lazy.shape, budget_bytes=budget, bytes_per_voxel=1.0, halo=halo,
                                core_slices=-(-nz // threads))  # fmt: skip
    if on_plan is not None:
        on_plan(
            {
                "bricks": len(bricks),
                "slices_per_brick": bricks[0].z1 - bricks[0].z0,
                "halo_slices": halo,
                "max_memory_gb": budget / 1e9,
                "volume_gb": lazy.nbytes / 1e9,
            }
        )
    timings, skipped, notes = {}, {}, []
    clock = time.perf_counter

    def stage(name, fn, items, **kwargs):
        tell(name, 0, len(items))
        t0 = clock()
        out = []
        for done, r in enumerate(bk.run_tasks(fn, items, client=client, **kwargs), start=1):
            out.append(r)
            tell(name, done, len(items))
        timings[name] = round(timings.get(name, 0.0) + clock() - t0, 4)
        return out

    # 1. grey values: ranges, and the threshold from the whole volume's histogram
    method, _ = parse_threshold(opt.threshold)
    # integer scans, unsmoothed: the distinct values give the histogram in the same pass
    want_uniques = (
        (method == "otsu" or method.startswith("multi-otsu") or lazy.meta.get("units") == "HU")
        and inp.smooth_sigma == 0
        and np.issubdtype(lazy.dtype, np.integer)
    )
    parts = stage("grey values", bk.grey_brick, bricks, inp=inp, uniques=want_uniques)
    roi_voxels = sum(p.roi_voxels for p in parts)
    if roi_voxels == 0:
        raise ValueError("the region of interest is empty")
    t0 = clock()
    method, threshold, (lo, hi), hist = _threshold(opt, inp, bricks, parts, client)
    timings["threshold"] = round(clock() - t0, 4)
    inp.threshold = float(threshold)
    inp.grey_range = (
        min(p.roi_min for p in parts),
        max(p.roi_max for p in parts),
    )

    # 2. the additive measures
    ms = stage("measures", bk.measure_brick, bricks, inp=inp, three_d=three_d, threads=threads)
    bone_per_slice = np.concatenate([m.bone for m in ms])
    n_bone = int(bone_per_slice.sum())
    side = "at or below" if opt.invert else "above"
    if n_bone == 0 or n_bone == roi_voxels:
        what = "empty: no voxel is" if n_bone == 0 else "all bone: every voxel is"
        raise ValueError(
            f"the segmentation is {what} {side} the threshold {threshold:g} "
            f"(grey values {lo:g} to {hi:g}); check --threshold / --invert"
        )
    if lazy.meta.get("units") == "HU" and hist is not None:
        note = hu_threshold_note(*hist, float(threshold), opt.invert)
        if note:
            notes.append(note)
    tv_mm3 = float(roi_voxels) * float(np.prod(vox))
    report = {
        "input": {
            "source": lazy.source,
            "shape_zyx": list(lazy.shape),
            "voxel_size_mm": list(vox),
            "origin_mm": list(lazy.origin_mm),
            "dimensions": 3 if three_d else 2,
            "dtype": str(lazy.dtype),
            "grey_range": [min(p.raw_min for p in parts), max(p.raw_max for p in parts)],
            **{k_: v for k_, v in lazy.meta.items()},
        },
        "roi_voxels": int(roi_voxels),
        "tv_mm3": tv_mm3,
        "segmentation": {
            "method": method,
            "threshold": float(threshold),
            "bone_is": "dark (value <= threshold)" if opt.invert else "bright (value > threshold)",
            "smooth_sigma_voxels": inp.smooth_sigma,
        },
    }
    bv_tv = n_bone / roi_voxels
    report.update(bv_tv=bv_tv, porosity=1.0 - bv_tv, tbv=bv_tv)
    report["mtpt_mm"] = morph.mtpt_summary([v for m in ms for v in m.mtpt])
    tn = morph.tn_summary([v for m in ms for v in m.tn], [c for m in ms for c in m.tn_centroids])
    report["tn_centroids_mm"] = tn.pop("centroids_mm")
    report["tn"] = tn

    shown = {}
    if not three_d:
        for key, what in SKIP_2D.items():
            skipped[key] = f"{what} needs a 3-D volume; the input is one 2-D image"
    else:
        codes = sum(m.euler_codes for m in ms)
        chi = int(codes @ bk.euler_table())
        report["euler_number"] = chi
        report["euler_connectivity"] = 26
        report["conn_d_per_mm3"] = (1.0 - chi) / tv_mm3
        report["conn_d_method"] = "(1 - euler_number) / TV, no edge correction"
        n_bodies, _, _ = bk.join_components(
            [m.bone_labels for m in ms], [m.bone_faces for m in ms], diagonal=True
        )
        report["bone_components"] = n_bodies
        report["pore_interconnectivity"] = _pore_report(ms)
        cells = sum(m.surface_codes for m in ms)
        bs = float(cells @ bk.surface_table(tuple(vox)))
        bv = float(cells @ bk._POPCOUNT) / 8.0 * float(np.prod(vox))
        report["bs_mm2"] = bs
        report["bs_bv_per_mm"] = bs / bv if bv > 0 else float("nan")
        report["bs_method"] = (
            "marching cubes at 0.5 on the binary image, interior of the ROI (cut faces excluded);"
            " BV over the same cells"
        )
        report["tb_th_plate_model_mm"] = 2.0 / report["bs_bv_per_mm"] if bs > 0 else float("nan")
        pairs = sum(m.mil_pairs for m in ms)
        crossings = sum(m.mil_crossings for m in ms)
        try:
            report.update(
                morph.anisotropy_from_mil(*morph.intercepts_to_mil(pairs, crossings, vox))
            )
        except ValueError as exc:
            skipped["da"] = str(exc)
        if opt.thickness:
            stats = {}
            for phase in ("bone", "pores"):
                name = f"local thickness ({phase})"
                one = bk.plan_bricks(
                    lazy.shape,
                    budget_bytes=budget,
                    bytes_per_voxel=th.THICKNESS_BYTES_PER_VOXEL,
                    halo=inp.smooth_reach,
                    core_slices=brick_slices,
                )
                if len(one) == 1:  # the whole volume at once: its own largest sphere
                    parts_t = stage(name, th.thickness_brick, one, inp=inp, phase=phase, shown=k)
                    info = {
                        "bricks": 1,
                        "ridge_bricks": 1,
                        "halo_slices": 0,
                        "max_radius_mm": parts_t[0].radius_mm,
                        "ridge_spheres": parts_t[0].ridge_spheres,
                    }
                else:
                    parts_t, info = _thickness_in_bricks(
                        stage, name, lazy.shape, inp=inp, phase=phase, budget=budget,
                        core_slices=brick_slices, shown=k,
                    )  # fmt: skip
                table = morph.ValueCounts.merge(p.table for p in parts_t)
                stats[phase] = morph.table_stats(table)
                shown[phase] = next(p.shown for p in parts_t if p.shown is not None)
                report.setdefault("thickness_bricks", {})[phase] = info
            t_s, s_s = stats["bone"], stats["pores"]
            report["tb_th_mm"] = t_s["mean_mm"]
            report["tb_th_sd_mm"] = t_s["sd_mm"]
            report["tb_th_max_mm"] = t_s["max_mm"]
            report["tb_sp_mm"] = s_s["mean_mm"]
            report["tb_sp_sd_mm"] = s_s["sd_mm"]
            report["tb_n_per_mm"] = 1.0 / (t_s["mean_mm"] + s_s["mean_mm"])
            report["thickness_method"] = (
                "local thickness (Hildebrand & Ruegsegger 1997): diameter 2 D of the largest "
                "inscribed sphere, D = distance to the nearest other-phase voxel centre; the "
                "volume edge is not a boundary; Tb.N = 1/(Tb.Th + Tb.Sp)"
            )
            report["pore_size_mm"] = s_s
            report["tb_th_distribution_mm"] = t_s
            if t_s["mean_mm"] < 4 * min(vox):
                notes.append(
                    f"Tb.Th {t_s['mean_mm']:.4g} mm is under 4 voxels: thickness is resolved to "
                    "about one voxel, expect large relative errors"
                )
        else:
            for key in ("tb_th_mm", "tb_sp_mm", "tb_n_per_mm", "pore_size_mm"):
                skipped[key] = "local thickness not requested (--no-thickness)"

    report["glcm"] = merge_glcm_features(m.glcm for m in ms)
    report["glcm"]["quantization"] = "equal-width bins between the ROI's min and max grey value"

    t0 = clock()
    tell("profiles", 0, 1)
    raw_k = lazy.slab(k, k + 1)[0]
    mask_k, roi_k = inp.bone(k, k + 1)
    mask_k, roi_k = mask_k[0], roi_k[0]
    q = quantize(raw_k, opt.quantize_levels, mask=roi_k if roi_k.any() else None)
    px, py = mean_profiles(q)
    fx = fit_bezier(px, initial_points=opt.bezier_points, mse_threshold=opt.bezier_mse)
    fy = fit_bezier(py, initial_points=opt.bezier_points, mse_threshold=opt.bezier_mse)
    report["profiles"] = {
        "slice": k,
        "quantize_levels": opt.quantize_levels,
        "profile_x": px,
        "profile_y": py,
        "fit_x": fx.to_dict(),
        "fit_y": fy.to_dict(),
        "method": "Ahsan et al. 2.2-2.3: P_x = column means, P_y = row means of the quantised "
        "slice (levels 0..l-1); Algorithm 1 segmented Bezier fit, control points = samples",
    }
    timings["profiles"] = round(clock() - t0, 4)
    tell("profiles", 1, 1)

    pmap = pslices = None
    if map_half is not None:
        from scaffold.imaging.porosity_map import PorosityMap

        used = tuple((2 * h + 1) * v for h, v in zip(map_half, vox, strict=True))
        map_vox = tuple(v * opt.map_stride for v in vox)
        pmap = PorosityMap(
            porosity=np.concatenate([m.porosity_map for m in ms]),
            voxel_size_mm=map_vox,
            origin_mm=lazy.origin_mm,
            window_mm=used if three_d else (0.0, used[1], used[2]),
        )
        pslices = PorosityMap(
            porosity=np.concatenate([m.porosity_slices for m in ms]),
            voxel_size_mm=map_vox,
            origin_mm=lazy.origin_mm,
            window_mm=(0.0, used[1], used[2]),
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            values = pmap.porosity[np.isfinite(pmap.porosity)]
        report["porosity_map"] = {
            "window_mm": list(pmap.window_mm),
            "window_slices_mm": list(pslices.window_mm),
            "mean": float(values.mean()),
            "min": float(values.min()),
            "max": float(values.max()),
            "method": "moving-window pore fraction (box window clipped to the volume and ROI)",
            "stride_voxels": int(opt.map_stride),
            "shape_zyx": list(pmap.porosity.shape),
        }
        if max(pmap.window_mm) <= max(vox) * 1.0001:
            notes.append("the porosity window is one voxel: the map is the segmentation itself")
    else:
        skipped["porosity_map"] = "no --porosity-map requested"

    report["bricks"] = len(bricks)
    report["brick_plan"] = {
        "max_memory_gb": budget / 1e9,
        "measure_bricks": len(bricks),
        "measure_halo_slices": halo,
        "slices_per_brick": bricks[0].z1 - bricks[0].z0,
        "scheduler": "local" if client is None else "dask",
    }
    report["skipped"] = skipped
    report["warnings"] = notes
    report["parameters"] = {
        "threshold": str(opt.threshold),
        "smooth_sigma_voxels": opt.smooth_sigma,
        "invert": opt.invert,
        "window_mm": opt.window_mm,
        "map_stride": opt.map_stride,
        "glcm_levels": opt.glcm_levels,
        "glcm_distances": list(opt.glcm_distances),
        "glcm_angles_deg": list(opt.glcm_angles),
        "quantize_levels": opt.quantize_levels,
        "bezier_points": opt.bezier_points,
        "bezier_mse": opt.bezier_mse,
        "slice": k,
        "device": device,
        "max_memory_gb": budget / 1e9,
    }
    report["timings_s"] = timings
    report["versions"] = _versions()
    for note in notes:
        warnings.warn(note, stacklevel=2)
    return Analysis(
        report=_clean(report),
        volume=lazy,
        slice_index=k,
        slice_grey=raw_k,
        slice_mask=mask_k & roi_k,
        slice_roi=roi_k,
        quantized=q,
        profiles={"x": (px, fx), "y": (py, fy)},
        slice_thickness_mm=shown.get("bone"),
        slice_spacing_mm=shown.get("pores"),
        porosity_map=pmap,
        porosity_slices=pslices,
    )


def _thickness_in_bricks(stage, name, shape, *, inp, phase, budget, core_slices, shown):
    """Local thickness of a volume that does not fit at once, in two passes over z-bricks.

    Pass 1 (``"<name>: ridge"``, :func:`scaffold.imaging.thickness.ridge_brick`): exact
    distances and the distance ridge of each core, the halo grown until the distances are
    exact; the first brick finds the halo the others start from. Pass 2 (``name``,
    :func:`~scaffold.imaging.thickness.paint_brick`): every brick's core painted from the
    ridge spheres of the whole volume, with no halo. Returns the bricks' parts and the
    report's ``thickness_bricks`` entry.
    """
    from scaffold.imaging import bricks as bk
    from scaffold.imaging import thickness as th

    hood = morph.RIDGE_HOOD

    def ridge_plan(z0, halo, room):  # bricks over slices z0.. with this halo, in ``room`` bytes
        rest = bk.plan_bricks((shape[0] - z0, *shape[1:]), budget_bytes=room,
                              bytes_per_voxel=th.RIDGE_BYTES_PER_VOXEL
                              + th.READ_BYTES_PER_VOXEL,
                              halo=halo + hood + inp.smooth_reach,
                              halo_bytes_per_voxel=th.READ_BYTES_PER_VOXEL,
                              core_slices=core_slices)  # fmt: skip
        return [bk.Brick(i, z0 + r.z0, z0 + r.z1) for i, r in enumerate(rest)]

    # The first brick finds the halo and how many ridge spheres a slice holds; the rest of the
    # volume is planned with that halo, in the budget less the spheres kept (with a margin).
    r_bricks = ridge_plan(0, th.FIRST_HALO, budget)
    found = stage(f"{name}: ridge", th.ridge_brick, r_bricks[:1], inp=inp, phase=phase)
    if len(r_bricks) > 1:
        per_slice = len(found[0].radii) / (r_bricks[0].z1 - r_bricks[0].z0)
        kept = 1.25 * th.CENTRE_BYTES * per_slice * shape[0]
        room = max(budget - kept, 0.25 * budget)
        r_bricks = r_bricks[:1] + ridge_plan(r_bricks[0].z1, found[0].halo, room)
    found += stage(f"{name}: ridge", th.ridge_brick, r_bricks[1:], inp=inp, phase=phase,
                   first_halo=found[0].halo)  # fmt: skip
    halo = max(f.halo for f in found) + hood
    if not any(f.any_other for f in found):
        raise ValueError("the region holds only one phase; local thickness needs both")
    spheres = th.RidgeSpheres(found, shape)
    del found
    # a paint brick holds its voxels and the spheres centred within the largest radius of it
    per_slice = th.PAINT_BYTES_PER_SPHERE * len(spheres) / shape[0]  # bytes, on average
    reach = spheres.reach_slices(inp.volume.voxel_size_mm[0])
    room = max(budget - spheres.nbytes - 2 * reach * per_slice, 0.25 * budget)
    p_bricks = bk.plan_bricks(shape, budget_bytes=room,
                              bytes_per_voxel=th.PAINT_BYTES_PER_VOXEL
                              + per_slice / (shape[1] * shape[2]),
                              halo=inp.smooth_reach, core_slices=core_slices)  # fmt: skip
    parts = stage(name, th.paint_brick, p_bricks, inp=inp, phase=phase, spheres=spheres,
                  shown=shown)  # fmt: skip
    return parts, {
        "bricks": len(p_bricks),
        "ridge_bricks": len(r_bricks),
        "halo_slices": halo,
        "max_radius_mm": spheres.max_radius_mm,
        "ridge_spheres": len(spheres),
    }


def _pore_report(ms) -> dict:
    """Pore interconnectivity from the bricks' 6-connected pore labels."""
    from scaffold.imaging import bricks as bk

    n_pores = int(sum(int(m.pore_sizes[1:].sum()) for m in ms))
    if n_pores == 0:
        raise ValueError("there are no pores in the region of interest")
    n, base, comp = bk.join_components(
        [m.pore_labels for m in ms], [m.pore_faces for m in ms], diagonal=False
    )
    sizes = np.concatenate([m.pore_sizes[1:] for m in ms])
    opened = np.concatenate([m.pore_open[1:] for m in ms])
    comp_size = np.bincount(comp, weights=sizes, minlength=n)
    comp_open = np.zeros(n, dtype=bool)
    comp_open[comp[opened]] = True
    return {
        "interconnectivity": float(comp_size[comp_open].sum()) / n_pores,
        "pore_components": int(n),
        "closed_pores": int(n - np.count_nonzero(comp_open)),
        "connectivity": 6,
    }


@dataclass(frozen=True, kw_only=True)
class SliceSegmentation:
    """The whole volume's segmentation threshold, and chosen slices segmented with it.

    Attributes
    ----------
    threshold : float
    method : str
    bone_fraction : float
        Bone voxels / voxels of the whole volume.
    masks : (K, Y, X) bool
        Bone on the chosen slices.
    grey : (K, Y, X) array
        Their grey values, in the file's dtype.
    """

    threshold: float
    method: str
    bone_fraction: float
    masks: np.ndarray
    grey: np.ndarray


def segment_slices(
    volume,
    slices,
    *,
    threshold="otsu",
    smooth_sigma: float = 0.0,
    invert: bool = False,
    max_memory: float | None = None,
) -> SliceSegmentation:
    """Segment some slices of a scan with the threshold of the whole scan, read brick by brick.

    What ``scaffold toolpath`` needs from a big stack: the layers' slices only, thresholded as
    :func:`scaffold.imaging.segment.segment` would threshold the whole volume (the same value,
    from the streamed histogram), without the volume ever being in memory whole.

    Parameters
    ----------
    volume : Volume or LazyVolume
    slices : sequence of int
        Slice indices (repeats allowed).
    threshold, smooth_sigma, invert
        As :func:`scaffold.imaging.segment.segment`.
    max_memory : float [bytes], optional
        Working-memory budget of one brick (default a quarter of the available memory).

    Returns
    -------
    SliceSegmentation
    """
    from scaffold.imaging import bricks as bk
    from scaffold.imaging.segment import parse_threshold
    from scaffold.runtime.device import available_memory_bytes

    lazy = _as_lazy(volume)
    opt = AnalysisOptions(threshold=threshold, smooth_sigma=smooth_sigma, invert=invert)
    method, _ = parse_threshold(opt.threshold)
    inp = bk.SlabInput(
        volume=lazy, roi=None, smooth_sigma=float(smooth_sigma), threshold=0.0,
        bone_above=not invert, grey_range=(0.0, 1.0), glcm_levels=2, glcm_distances=(1,),
        glcm_angles=(0.0,), map_half=None,
    )  # fmt: skip
    budget = max_memory or DEFAULT_MEMORY_FRACTION * available_memory_bytes()
    bricks = bk.plan_bricks(
        lazy.shape, budget_bytes=budget, bytes_per_voxel=bk.MEASURE_BYTES_PER_VOXEL,
        halo=inp.smooth_reach,
    )  # fmt: skip
    want_uniques = (
        method != "number" and smooth_sigma == 0 and np.issubdtype(lazy.dtype, np.integer)
    )
    parts = [bk.grey_brick(b, inp=inp, uniques=want_uniques) for b in bricks]
    method, t, (lo, hi), _ = _threshold(opt, inp, bricks, parts, None)
    inp.threshold = float(t)
    n_bone = sum(bk.bone_count_brick(b, inp=inp) for b in bricks)
    total = int(np.prod(lazy.shape, dtype=np.int64))
    side = "at or below" if invert else "above"
    if n_bone == 0 or n_bone == total:
        what = "empty: no voxel is" if n_bone == 0 else "all bone: every voxel is"
        raise ValueError(
            f"the segmentation is {what} {side} the threshold {t:g} "
            f"(grey values {lo:g} to {hi:g}); check --threshold / --invert"
        )
    idx = [int(k) for k in slices]
    masks = np.stack([inp.bone(k, k + 1)[0][0] for k in idx])
    grey = np.stack([lazy.slab(k, k + 1)[0] for k in idx])
    return SliceSegmentation(
        threshold=float(t), method=method, bone_fraction=n_bone / total, masks=masks, grey=grey
    )
