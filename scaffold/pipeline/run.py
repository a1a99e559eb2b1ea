"""From a CT volume to a graded scaffold in one call: what ``scaffold run`` computes (no files).

Stages: :func:`scaffold.imaging.analysis.analyze` (segmentation, morphometry, profiles and the
moving-window porosity map) -> :func:`scaffold_porosity` (the map at print scale, limited to what
the lattice can make) -> :func:`scaffold.generation.generate.generate` (a graded TPMS cut to the
scan's box).

Scale. A micro-CT region of trabecular bone is a fraction of a millimetre across (the shipped
shrew scan is 0.47 mm); a printed part is millimetres. The scan is mapped onto the part by one
factor, ``scale`` (print mm per scan mm; :func:`print_scale` picks it so the longest edge is
``size_mm``): the porosity map's voxel becomes ``voxel * scale`` on the part and the box is the
scan's box times ``scale``. The porosity *values* are not scaled: where the bone is 70% void, the
scaffold is 70% void. The map's window defaults to one unit cell at print scale
(``cell_size / scale`` on the scan), because a TPMS cell is the smallest thing whose porosity can
be set.

Direct-print toolpaths (Ahsan et al.) are planned from the same scan by ``scaffold toolpath``
(:mod:`scaffold.printer.toolpath`), which ``scaffold run`` calls with the same scale.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from scaffold.imaging.volume import Volume

DEFAULT_POROSITY_LIMITS = (0.4, 0.9)
"""Porosity range a bone-derived scaffold is held to by default: below 0.4 pores close up for
cells and vessels, above 0.9 struts get too thin to carry load or to print (void fractions)."""


@dataclass(frozen=True, kw_only=True)
class PipelineSpec:
    """What ``scaffold run`` makes from a scan.

    Attributes
    ----------
    size_mm : float [mm], optional
        Longest edge of the printed part; sets ``scale`` (one of the two is given).
    scale : float, optional
        Print mm per scan mm.
    threshold : str or float
        Segmentation threshold (see :class:`~scaffold.imaging.analysis.AnalysisOptions`).
    invert : bool
        Bone is the dark phase.
    smooth_sigma : float [voxels]
    window_mm : float [mm], optional
        Porosity-map window on the scan; default one unit cell at print scale.
    thickness : bool
        Measure local thickness (Tb.Th, Tb.Sp, pore sizes) and draw its figure.
    surface : str
        TPMS surface of the scaffold.
    kind : {'network', 'sheet'}
    cell_size : float [mm]
        Unit-cell edge on the printed part.
    voxel : float [mm], optional
        Scaffold grid spacing on the part; default ``cell_size / 25``.
    porosity_limits : (2,) float
        The map is clipped to this range (and to what the surface reaches).
    make_scaffold : bool
        Build the graded TPMS (False: analysis only, e.g. for a toolpath-only run).
    correct_regions : bool
        Re-calibrate per region until each is within 0.005 of its target.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    """

    size_mm: float | None = 10.0
    scale: float | None = None
    threshold: object = "otsu"
    invert: bool = False
    smooth_sigma: float = 0.0
    window_mm: float | None = None
    thickness: bool = True
    surface: str = "gyroid"
    kind: str = "network"
    cell_size: float = 2.5
    voxel: float | None = None
    porosity_limits: tuple[float, float] = DEFAULT_POROSITY_LIMITS
    make_scaffold: bool = True
    correct_regions: bool = False
    device: str = "cpu"

    def __post_init__(self):
        from scaffold.design.surfaces import KIND_NAMES, SURFACE_NAMES

        if (self.size_mm is None) == (self.scale is None):
            raise ValueError("give either a part size (--size MM) or a scale (--scale), not both")
        for name, v in (("--size", self.size_mm), ("--scale", self.scale)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name, v in (("--cell-size", self.cell_size), ("--voxel", self.voxel)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive length in mm, got {v!r}")
        if self.window_mm is not None and not (
            math.isfinite(self.window_mm) and self.window_mm > 0
        ):
            raise ValueError(f"--window must be a positive length in mm, got {self.window_mm!r}")
        if self.surface not in SURFACE_NAMES or self.surface == "periodic":
            valid = ", ".join(s for s in SURFACE_NAMES if s != "periodic")
            raise ValueError(f"unknown surface {self.surface!r} for scaffold run; valid: {valid}")
        if self.kind not in KIND_NAMES:
            raise ValueError(f"unknown kind {self.kind!r}; valid: {', '.join(KIND_NAMES)}")
        lo, hi = (float(v) for v in self.porosity_limits)
        if not 0.0 < lo < hi < 1.0:
            raise ValueError(
                f"--porosity-limits must be two void fractions 0 < LO < HI < 1, got {lo:g} {hi:g}"
            )


@dataclass(frozen=True, kw_only=True)
class ScaffoldPorosity:
    """The scan's porosity map laid onto the printed part.

    Attributes
    ----------
    field : SampledField
        Target porosity on the part (x, y, z spacing in mm), clipped to ``limits``.
    domain : Domain
        The part: the scan's box times ``scale``.
    limits : (2,) float
        The range the map was clipped to.
    clipped_low, clipped_high : int
        Map voxels raised to ``limits[0]`` / lowered to ``limits[1]``.
    filled : int
        Map voxels without data (outside the region of interest) set to the map's mean.
    """

    field: object
    domain: object
    limits: tuple[float, float]
    clipped_low: int
    clipped_high: int
    filled: int


@dataclass(frozen=True, kw_only=True)
class PipelineResult:
    """What :func:`run_pipeline` made.

    Attributes
    ----------
    analysis : Analysis
        The scan's analysis (report, masks, maps).
    scale : float
        Print mm per scan mm.
    porosity : ScaffoldPorosity or None
    scaffold : scaffold.generation.generate.Result or None
        The graded TPMS mesh and its report (None with ``make_scaffold=False``).
    report : dict
        JSON-ready summary of the run (scale, map, achieved vs target per region).
    """

    analysis: object
    scale: float
    porosity: ScaffoldPorosity | None
    scaffold: object
    report: dict


def print_scale(volume: Volume, *, size_mm: float | None = None, scale: float | None = None):
    """Print mm per scan mm: ``scale`` itself, or the factor making the longest edge ``size_mm``.

    Parameters
    ----------
    volume : Volume
        The scan (extent = shape x voxel size).
    size_mm, scale : float, optional
        Exactly one of them.

    Returns
    -------
    float
    """
    if (size_mm is None) == (scale is None):
        raise ValueError("give either a part size or a scale")
    if scale is not None:
        return float(scale)
    extent = np.asarray(volume.shape) * np.asarray(volume.voxel_size_mm)
    if volume.is_2d:
        extent = extent[1:]
    return float(size_mm) / float(extent.max())


def scaffold_porosity(
    pmap,
    *,
    scale: float,
    limits: tuple[float, float] = DEFAULT_POROSITY_LIMITS,
    reachable: tuple[float, float] = (0.0, 1.0),
) -> ScaffoldPorosity:
    """Lay a porosity map onto the printed part, ``scale`` times larger.

    Parameters
    ----------
    pmap : PorosityMap
        Porosity (void fraction) per scan voxel, ``[z, y, x]``, NaN outside the ROI.
    scale : float
        Print mm per scan mm.
    limits : (2,) float
        Design range the values are clipped to (void fractions).
    reachable : (2,) float
        What the lattice reaches; the range is narrowed to it.

    Returns
    -------
    ScaffoldPorosity
        The field's node ``[0, 0, 0]`` sits at the centre of scan voxel ``[0, 0, 0]``, i.e. half a
        scaled voxel inside the part's corner; the part is ``shape * voxel * scale``.
    """
    from scaffold.design.grading import SampledField
    from scaffold.design.specs import Domain

    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    lo = max(float(limits[0]), float(reachable[0]))
    hi = min(float(limits[1]), float(reachable[1]))
    if not lo < hi:
        raise ValueError(
            f"the porosity limits {limits[0]:g}-{limits[1]:g} do not overlap what the lattice "
            f"reaches ({reachable[0]:.2f}-{reachable[1]:.2f})"
        )
    values = np.asarray(pmap.porosity, dtype=np.float64)
    missing = ~np.isfinite(values)
    if missing.all():
        raise ValueError("the porosity map holds no value inside the region of interest")
    values = np.where(missing, np.nanmean(values), values)
    low, high = values < lo, values > hi
    values = np.clip(values, lo, hi)
    vz, vy, vx = (float(v) * scale for v in pmap.voxel_size_mm)
    nz, ny, nx = values.shape
    spacing = (vx, vy, vz)
    field = SampledField(
        values=values.astype(np.float32),
        origin=(0.5 * vx, 0.5 * vy, 0.5 * vz),
        spacing=spacing,
        description=f"scan porosity map x{scale:.4g}, clipped to {lo:g}-{hi:g}",
    )
    domain = Domain.box(nx * vx, ny * vy, nz * vz)
    return ScaffoldPorosity(
        field=field,
        domain=domain,
        limits=(lo, hi),
        clipped_low=int(low.sum()),
        clipped_high=int(high.sum()),
        filled=int(missing.sum()),
    )


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())}


def run_pipeline(
    volume: Volume,
    spec: PipelineSpec | None = None,
    *,
    roi: np.ndarray | None = None,
    progress: Callable[[str], None] | None = None,
) -> PipelineResult:
    """Analyse a scan and build the graded TPMS scaffold its porosity map asks for.

    Parameters
    ----------
    volume : Volume
        Grey values ``[z, y, x]`` with their voxel size [mm].
    spec : PipelineSpec, optional
    roi : (Z, Y, X) bool, optional
        Analysed voxels (default all).
    progress : callable(str), optional
        Called with each stage's name as it starts.

    Returns
    -------
    PipelineResult

    Raises
    ------
    ValueError
        Bad options, an empty or all-bone segmentation, a 2-D image with a scaffold asked for.
    """
    from scaffold.design.specs import Grid, Lattice
    from scaffold.fields.calibration import calibrate
    from scaffold.generation.generate import generate
    from scaffold.imaging.analysis import AnalysisOptions, analyze

    spec = spec or PipelineSpec()
    if volume.is_2d and spec.make_scaffold:
        raise ValueError(
            "a single 2-D image has no 3-D porosity map to grade a scaffold by; "
            "give a stack, or plan only the toolpath (--no-scaffold)"
        )
    scale = print_scale(volume, size_mm=spec.size_mm, scale=spec.scale)
    window = spec.window_mm if spec.window_mm is not None else spec.cell_size / scale
    window = max(window, max(volume.voxel_size_mm))
    # the map is sampled every quarter window (the window resolves no finer): a big scan's
    # map then has a few hundred points a side, not the scan's thousands of voxels
    stride = max(1, int(window / (4.0 * max(volume.voxel_size_mm))))
    options = AnalysisOptions(
        threshold=spec.threshold,
        smooth_sigma=spec.smooth_sigma,
        invert=spec.invert,
        window_mm=window,
        map_stride=stride,
        thickness=spec.thickness and not volume.is_2d,
        device=spec.device,
    )
    stages = None
    if progress is not None:

        def stages(stage: str, done: int, total: int) -> None:
            if done == 0:
                progress(stage)

    analysis = analyze(volume, options, roi=roi, progress=stages)
    extent = [float(n * h * scale) for n, h in zip(volume.shape, volume.voxel_size_mm, strict=True)]
    report = {
        "scale": scale,
        "scale_meaning": "print mm per scan mm; porosity values are not scaled",
        "scan_extent_mm_zyx": [
            float(n * h) for n, h in zip(volume.shape, volume.voxel_size_mm, strict=True)
        ],
        "part_extent_mm_zyx": extent,
        "window_mm": window,
        "window_print_mm": window * scale,
        "bone": {
            "bv_tv": analysis.report["bv_tv"],
            "porosity": analysis.report["porosity"],
            "porosity_map": _stats(analysis.porosity_map.porosity),
        },
        "spec": {
            "surface": spec.surface,
            "kind": spec.kind,
            "cell_size_mm": spec.cell_size,
            "porosity_limits": list(spec.porosity_limits),
        },
    }
    if not spec.make_scaffold:
        return PipelineResult(
            analysis=analysis, scale=scale, porosity=None, scaffold=None, report=report
        )
    reachable = calibrate(spec.surface, spec.kind).reachable
    porosity = scaffold_porosity(
        analysis.porosity_map, scale=scale, limits=spec.porosity_limits, reachable=reachable
    )
    lattice = Lattice(
        surface=spec.surface, kind=spec.kind, porosity=porosity.field, cell_size=spec.cell_size
    )
    voxel = spec.voxel if spec.voxel is not None else spec.cell_size / 25
    grid = Grid.covering(porosity.domain, voxel=voxel)
    result = generate(
        lattice,
        porosity.domain,
        grid,
        device=spec.device,
        correct_regions=spec.correct_regions,
        progress=progress,
    )
    rows = result.report["porosity_regions"]
    report["porosity_map_on_part"] = {
        **_stats(porosity.field.values),
        "limits": list(porosity.limits),
        "clipped_low": porosity.clipped_low,
        "clipped_high": porosity.clipped_high,
        "filled": porosity.filled,
        "map_voxel_mm_xyz": list(porosity.field.spacing),
    }
    report["scaffold"] = {
        "porosity_target": result.report["porosity_target"],
        "porosity_voxel": result.report["porosity_voxel"],
        "porosity_mesh": result.report["porosity_mesh"],
        "region_max_error": result.report["porosity_region_max_error"],
        "regions": len(rows),
        "watertight": result.report["watertight"],
        "bodies": result.report["bodies"],
        "triangles": result.report["triangles"],
    }
    return PipelineResult(
        analysis=analysis, scale=scale, porosity=porosity, scaffold=result, report=report
    )
