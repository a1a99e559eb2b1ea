"""The public Python API: what a script or a notebook calls (``import scaffold``).

Each function takes the command line's options as keywords (same names, same defaults, lengths in
mm) and returns a result object (:mod:`scaffold.api.results`): values, not files; each result's
``save`` writes a file. The commands of :mod:`scaffold.cli` are thin layers over these.

Devices: ``device='cpu' | 'cuda' | 'cuda:N' | 'auto'``. Where a function takes an array, a Warp
array's device is the default (the device follows the data); otherwise the CPU, as on the
command line.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from scaffold.api.results import Analysis, PrintProgram, Report, Scaffold, Stiffness

PathLike = str | os.PathLike

BONE_HU = 200.0
"""Default bone threshold of ``toolpath`` for CT in Hounsfield units."""


def _device_of(data, device: str | None) -> str:
    """``device``, or the device a Warp array lives on, else ``'cpu'``."""
    if device is not None:
        return device
    found = getattr(data, "device", None)
    return str(found) if found is not None and not isinstance(data, np.ndarray) else "cpu"


def _host(data) -> np.ndarray:
    """A NumPy array of ``data`` (a Warp array is copied to the host)."""
    if hasattr(data, "numpy") and not isinstance(data, np.ndarray):
        return data.numpy()
    return np.asarray(data)


# --------------------------------------------------------------------------------------------
# volumes


def load_volume(path: PathLike, *, voxel_size: float | tuple[float, float, float] | None = None):
    """Read a CT image (file, folder of slices or glob pattern) into memory.

    Parameters
    ----------
    path : str or path-like
        TIFF (multi-page), a folder or glob of TIFF/PNG/BMP/JPEG/DICOM slices, a DICOM file,
        NRRD, NIfTI, ``.npy`` or ``.npz``.
    voxel_size : float or (3,) float [mm], optional
        One value or ``(z, y, x)``; overrides the file's metadata (required where the file
        records none).

    Returns
    -------
    Volume
        ``data`` ``(Z, Y, X)`` in the file's dtype, ``voxel_size_mm`` ``(z, y, x)`` [mm],
        ``origin_mm``, ``source`` and ``meta``.

    Examples
    --------
    >>> vol = scaffold.load_volume("scan.tif")  # doctest: +SKIP
    >>> vol.voxel_size_mm  # doctest: +SKIP
    (0.0041, 0.0041, 0.0041)
    """
    from scaffold.io.images import load_volume as read

    return read(path, voxel_size=voxel_size)


def _lazy_volume(volume, voxel_size):
    """A :class:`LazyVolume` from a path, a Volume, a LazyVolume or an array."""
    from scaffold.imaging.volume import LazyVolume, Volume
    from scaffold.io.images import open_volume

    if isinstance(volume, (str, os.PathLike)):
        return open_volume(volume, voxel_size=voxel_size)
    if isinstance(volume, LazyVolume):
        if voxel_size is not None:
            volume = dataclasses.replace(volume, voxel_size_mm=voxel_size)
        return volume
    if isinstance(volume, Volume):
        if voxel_size is not None:
            volume = dataclasses.replace(volume, voxel_size_mm=voxel_size)
        return LazyVolume.from_volume(volume)
    if voxel_size is None:
        raise ValueError(
            f"an array ({type(volume).__name__}) carries no voxel size: give voxel_size=MM "
            "(one value or z y x)"
        )
    return LazyVolume.from_volume(Volume(data=_host(volume), voxel_size_mm=voxel_size))


# --------------------------------------------------------------------------------------------
# generate


def _porosity_spec(porosity, *, map_voxel, map_origin, map_scale, porosity_limits, lattice):
    """(porosity for the Lattice, the map's own Domain or None)."""
    from scaffold.design.grading import SampledField
    from scaffold.imaging.porosity_map import PorosityMap

    if isinstance(porosity, (int, float, str, SampledField)) and not isinstance(porosity, bool):
        if isinstance(porosity, str):
            try:
                return float(porosity), None
            except ValueError:
                return porosity, None
        return porosity, None
    if isinstance(porosity, PorosityMap):
        from scaffold.fields.calibration import calibrate
        from scaffold.pipeline.run import scaffold_porosity

        reachable = calibrate(lattice["surface"], lattice["kind"]).reachable
        laid = scaffold_porosity(
            porosity, scale=float(map_scale), limits=porosity_limits, reachable=reachable
        )
        return laid.field, laid.domain
    values = _host(porosity)
    if values.ndim not in (2, 3) or not np.issubdtype(values.dtype, np.number):
        raise TypeError(
            "porosity must be a number, a grading string ('linear:z:0.5:0.8'), a PorosityMap "
            f"or a [z, y, x] array of void fractions, got {type(porosity).__name__}"
        )
    if map_voxel is None:
        raise ValueError("a porosity array needs map_voxel=MM (one value or x y z), mm per voxel")
    voxel = (map_voxel,) * 3 if np.ndim(map_voxel) == 0 else tuple(map_voxel)
    return (
        SampledField.from_voxels(
            values if values.ndim == 3 else values[None],
            voxel=tuple(float(v) * map_scale for v in voxel),
            corner=tuple(map_origin),
            description="porosity array",
        ),
        None,
    )


def _domain(*, box, cylinder, sphere, domain, shell, from_map):
    from scaffold.design.specs import Domain

    given = [n for n, v in (("box", box), ("cylinder", cylinder), ("sphere", sphere),
                            ("domain", domain)) if v is not None]  # fmt: skip
    if len(given) > 1:
        raise ValueError(f"give one domain, not {' and '.join(given)}")
    if isinstance(domain, Domain):
        if shell and domain.shell != shell:
            return dataclasses.replace(domain, shell=shell)
        return domain
    if domain is not None:
        from scaffold.io.mesh import load_domain

        return load_domain(domain, shell=shell)
    if cylinder is not None:
        return Domain.cylinder(*cylinder, shell=shell)
    if sphere is not None:
        return Domain.sphere(float(sphere), shell=shell)
    if box is None and from_map is not None:
        return dataclasses.replace(from_map, shell=shell)
    if np.ndim(box) == 0 and box is not None:
        box = (box,) * 3
    return Domain.box(*(box or (10.0, 10.0, 10.0)), shell=shell)


def generate(
    *,
    surface: str = "gyroid",
    kind: str = "network",
    porosity=0.7,
    cell_size=2.5,
    box: float | tuple[float, float, float] | None = None,
    cylinder: tuple[float, float] | None = None,
    sphere: float | None = None,
    domain=None,
    shell: float = 0.0,
    voxel: float | None = None,
    grid=None,
    terms=(),
    blend=None,
    fractal=None,
    map_voxel=None,
    map_origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    map_scale: float = 1.0,
    porosity_limits: tuple[float, float] | None = None,
    keep_islands: bool = False,
    mesher: str | None = None,
    region_size=None,
    correct: bool = False,
    device: str = "cpu",
    progress: bool | Callable[[str], None] = True,
) -> Scaffold:
    """Generate a closed TPMS scaffold, uniform or graded (``scaffold generate``).

    Parameters
    ----------
    surface : str
        TPMS surface: ``'gyroid'``, ``'schwarz-p'``, ``'schwarz-d'``, ``'iwp'``, ``'neovius'``,
        ``'lidinoid'``, ``'fischer-koch-s'``, ``'frd'``, ``'rod'`` or ``'periodic'`` (with
        ``terms``).
    kind : {'network', 'sheet'}
        ``network``: solid where ``phi <= c``; ``sheet``: solid where ``|phi| <= t``.
    porosity : float, str, PorosityMap, SampledField or (Z, Y, X) array
        Target void fraction: a number (default 0.7), ``'linear:AXIS:P0:P1'``,
        ``'radial:P_CENTRE:P_EDGE'``, a :class:`~scaffold.imaging.porosity_map.PorosityMap`
        (e.g. ``Analysis.porosity_map(window)``, laid onto the part ``map_scale`` times larger
        and clipped to ``porosity_limits``; its box is the default domain), or an array of void
        fractions ``[z, y, x]`` with ``map_voxel`` (NumPy or Warp).
    cell_size : float, (3,) float [mm] or str
        Unit-cell edge (default 2.5 mm), one per axis ``(x, y, z)``, or ``'linear:AXIS:A0:A1'``.
    box : float or (3,) float [mm], optional
        Box edges ``(x, y, z)``; the default domain is a 10 mm cube.
    cylinder : (2,) float [mm], optional
        Cylinder along z: ``(diameter, height)``.
    sphere : float [mm], optional
        Sphere diameter.
    domain : Domain or path-like, optional
        A :class:`~scaffold.design.specs.Domain`, or a closed mesh file (``.stl .obj .ply .off
        .3mf``, mm, kept where it is).
    shell : float [mm]
        Dense skin over the sides (top and bottom stay open).
    voxel : float [mm], optional
        Node spacing; default ``cell size / 25``. Exclusive with ``grid``.
    grid : int or Grid, optional
        Nodes along the longest domain edge (or a ready :class:`~scaffold.design.specs.Grid`).
    terms : sequence of (A, hx, hy, hz, lambda, p)
        Terms of the ``'periodic'`` surface.
    blend : str or Blend, optional
        ``'SURFACE:DIR:POS:WIDTH'`` (e.g. ``'schwarz-d:radial:3:1'``) or a
        :class:`~scaffold.design.grading.Blend`.
    fractal : (2,) float or Fractal, optional
        ``(ratio, amplitude)`` of hierarchical pores.
    map_voxel : float or (3,) float [mm], optional
        Voxel of a porosity array, ``(x, y, z)``.
    map_origin : (3,) float [mm]
        Where a porosity array's corner sits from the domain's corner.
    map_scale : float
        Print mm per map mm for a PorosityMap or array (a micro-CT map is a fraction of a mm).
    porosity_limits : (2,) float, optional
        Range a PorosityMap is clipped to (default 0.4-0.9, as ``scaffold run``).
    keep_islands : bool
        Keep solid pieces not connected to the main body.
    mesher : {'skimage', 'vtk', 'fused', 'warp'}, optional
        Marching-cubes backend (default by device).
    region_size : float or (3,) float [mm], optional
        Regions of ``report['porosity_regions']`` (default two cells).
    correct : bool
        Re-calibrate per region until each is within 0.005 of its target.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}
    progress : bool or callable(str)
        A progress bar (tqdm auto: a widget in Jupyter), or a callback given each stage's name.

    Returns
    -------
    Scaffold
        ``.mesh``, ``.report`` (``porosity_voxel``, ``watertight``, ...), ``.save(path)``.

    Raises
    ------
    ValueError
        An unknown name, a porosity the surface cannot reach, too coarse a grid, a mesh that is
        not watertight.

    Examples
    --------
    >>> s = scaffold.generate(surface="gyroid", kind="network", porosity=0.7, cell_size=2.5,
    ...                       box=(10, 10, 10), grid=96, device="cpu")  # doctest: +SKIP
    >>> s.report["porosity_voxel"]  # doctest: +SKIP
    0.7003
    >>> s.save("part.stl")  # doctest: +SKIP
    """
    from scaffold.api.progress import StageBar
    from scaffold.design.grading import Blend, Fractal
    from scaffold.design.specs import Grid, Lattice
    from scaffold.generation.generate import check_cell_fits, check_region_size
    from scaffold.generation.generate import generate as build
    from scaffold.pipeline.run import DEFAULT_POROSITY_LIMITS

    if not (isinstance(map_scale, (int, float)) and math.isfinite(map_scale) and map_scale > 0):
        raise ValueError(f"map_scale must be a positive number, got {map_scale!r}")
    porosity, map_domain = _porosity_spec(
        porosity,
        map_voxel=map_voxel,
        map_origin=map_origin,
        map_scale=map_scale,
        porosity_limits=tuple(porosity_limits or DEFAULT_POROSITY_LIMITS),
        lattice={"surface": surface, "kind": kind},
    )
    if isinstance(blend, str):
        blend = Blend.parse(blend)
    if fractal is not None and not isinstance(fractal, Fractal):
        ratio, amplitude = fractal
        fractal = Fractal(ratio=ratio, amplitude=amplitude)
    lattice = Lattice(
        surface=surface,
        kind=kind,
        porosity=porosity,
        cell_size=cell_size,
        terms=tuple(map(tuple, terms)),
        blend=blend,
        fractal=fractal,
    )
    part = _domain(
        box=box, cylinder=cylinder, sphere=sphere, domain=domain, shell=shell, from_map=map_domain
    )
    if isinstance(grid, Grid):
        if voxel is not None:
            raise ValueError("give voxel or grid, not both")
        nodes = grid
    elif grid is not None:
        if voxel is not None:
            raise ValueError("give voxel or grid, not both")
        nodes = Grid.covering(part, nodes=grid)
    else:
        nodes = Grid.covering(
            part, voxel=voxel if voxel is not None else lattice.min_cell_size / 25
        )
    check_cell_fits(lattice, part)
    with StageBar(4, desc="generate", enabled=progress) as bar:
        result = build(
            lattice,
            part,
            nodes,
            device=device,
            keep_islands=keep_islands,
            mesher=mesher,
            region_size=check_region_size(region_size),
            correct_regions=correct,
            progress=bar,
        )
    return Scaffold(
        mesh=result.mesh, report=result.report, lattice=lattice, domain=part, grid=nodes
    )


# --------------------------------------------------------------------------------------------
# analyze


def analyze(
    volume,
    *,
    voxel_size: float | tuple[float, float, float] | None = None,
    threshold: str | float = "otsu",
    smooth: float = 0.0,
    invert: bool = False,
    roi=None,
    roi_box: tuple[int, int, int, int, int, int] | None = None,
    window: float | tuple[float, float, float] | None = None,
    map_stride: int = 1,
    thickness: bool = True,
    glcm_levels: int = 8,
    glcm_distances: tuple[int, ...] = (1,),
    glcm_angles: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0),
    quantize_levels: int = 8,
    bezier_points: int = 4,
    bezier_mse: float = 0.01,
    slice_index: int | None = None,
    max_memory_gb: float | None = None,
    brick_slices: int | None = None,
    client=None,
    on_plan: Callable[[dict], None] | None = None,
    device: str | None = None,
    progress: bool | Callable[[str, int, int], None] = True,
) -> Analysis:
    """Segment a CT scan and measure it: morphometry, texture, profiles (``scaffold analyze``).

    Parameters
    ----------
    volume : path-like, Volume, LazyVolume or (Z, Y, X) array
        A file (anything :func:`load_volume` reads; opened lazily: a big scan is read brick by
        brick), a loaded volume, or grey values ``[z, y, x]`` (NumPy or Warp) with
        ``voxel_size``.
    voxel_size : float or (3,) float [mm], optional
        ``(z, y, x)``; overrides the file's (default: the file's own).
    threshold : {'otsu', 'gradient'}, 'multi-otsu:K' or float
        How bone is told from pore.
    smooth : float [voxels]
        Gaussian smoothing before thresholding.
    invert : bool
        Bone is the dark phase.
    roi : (Z, Y, X) bool array, optional
        Analysed voxels (nonzero).
    roi_box : (6,) int, optional
        ``(z0, z1, y0, y1, x0, x1)`` voxel box, half-open.
    window : float or (3,) float [mm], optional
        Moving window of a porosity map computed with the measures (see also
        :meth:`Analysis.porosity_map`).
    map_stride : int
        Keep every N-th voxel of that map.
    thickness : bool
        Local thickness (Tb.Th, Tb.Sp, pore sizes); the slowest measure.
    glcm_levels, glcm_distances, glcm_angles
        GLCM grey levels, pixel distances and angles [deg].
    quantize_levels, bezier_points, bezier_mse
        Profiles: levels ``l``, Bezier segment size ``s`` and error threshold ``E_thr``.
    slice_index : int, optional
        The slice shown and profiled (default the middle).
    max_memory_gb : float [GB], optional
        Working memory of one brick (default a quarter of the available memory).
    brick_slices : int, optional
        Bricks of this many slices whatever the budget (tuning).
    client : dask.distributed.Client, optional
        Run the bricks on this Dask cluster.
    on_plan : callable(dict), optional
        Called once before any brick is read, with the brick plan (``bricks``,
        ``slices_per_brick``, ``halo_slices``, ``max_memory_gb``, ``volume_gb``).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}, optional
        Default: a Warp array's device, else the CPU.
    progress : bool or callable(stage, done, total)
        Progress bars (tqdm auto), or a callback.

    Returns
    -------
    Analysis
        ``a['bv_tv']`` and every other report key, ``a.maps``, ``a.porosity_map(window)``.

    Examples
    --------
    >>> a = scaffold.analyze(scaffold.load_volume("scan.tif"))  # doctest: +SKIP
    >>> round(a["bv_tv"], 3)  # doctest: +SKIP
    0.293
    """
    from scaffold.api.progress import CountBar
    from scaffold.imaging.analysis import AnalysisOptions, crop_box, crop_to_mask
    from scaffold.imaging.analysis import analyze as measure

    dev = _device_of(volume, device)
    options = AnalysisOptions(
        threshold=threshold,
        smooth_sigma=smooth,
        invert=invert,
        window_mm=window,
        glcm_levels=glcm_levels,
        glcm_distances=tuple(glcm_distances),
        glcm_angles=tuple(glcm_angles),
        map_stride=map_stride,
        quantize_levels=quantize_levels,
        bezier_points=bezier_points,
        bezier_mse=bezier_mse,
        slice_index=slice_index,
        thickness=thickness,
        device=dev,
    )
    if max_memory_gb is not None and not (
        isinstance(max_memory_gb, (int, float)) and max_memory_gb > 0
    ):
        raise ValueError(f"--max-memory must be a positive number of GB, got {max_memory_gb!r}")
    if brick_slices is not None and brick_slices < 1:
        raise ValueError(f"--brick-slices must be at least 1 slice, got {brick_slices}")
    if roi is not None and roi_box is not None:
        raise ValueError("give roi or roi_box, not both")
    lazy = _lazy_volume(volume, voxel_size)
    mask = None
    if roi_box is not None:
        lazy = crop_box(lazy, roi_box)
    elif roi is not None:
        if isinstance(roi, (str, os.PathLike)):
            roi = _lazy_volume(roi, lazy.voxel_size_mm)
        elif hasattr(roi, "numpy") and not isinstance(roi, np.ndarray):
            roi = roi.numpy()  # a Warp array
        lazy, mask = crop_to_mask(lazy, roi)
    with CountBar(unit="brick", enabled=progress) as bar:
        result = measure(
            lazy,
            options,
            roi=mask,
            max_memory=None if max_memory_gb is None else max_memory_gb * 1e9,
            client=client,
            progress=bar,
            brick_slices=brick_slices,
            on_plan=on_plan,
        )
    return Analysis(result=result, options=options, roi=mask, max_memory_gb=max_memory_gb)


# --------------------------------------------------------------------------------------------
# toolpath


def _positive(name: str, v, *, allow_none=True):
    if v is None and allow_none:
        return
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number, got {v!r}")


def is_porosity_map_file(path) -> bool:
    """Whether ``path`` is a ``.npz`` holding a ``'porosity'`` array."""
    path = Path(path)
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as npz:
            return "porosity" in npz.files
    except (OSError, ValueError):
        return False


def _toolpath_inputs(source, *, voxel_size, threshold, smooth, invert, layers, layer_height,
                     scale, levels, window, options, d):  # fmt: skip
    """(values, masks, image porosity, voxel (z,y,x), pixel, info) of the layers' slices."""
    from scaffold.imaging.porosity_map import PorosityMap
    from scaffold.printer.contours import clean_mask

    info = {"input": str(source) if isinstance(source, (str, os.PathLike)) else _name(source)}
    pmap = None
    if isinstance(source, PorosityMap):
        pmap = source
    elif isinstance(source, (str, os.PathLike)) and is_porosity_map_file(source):
        from scaffold.io.maps import load_porosity_map

        pmap = load_porosity_map(source, voxel_size=voxel_size)
    if pmap is not None:
        data = pmap.porosity.astype(np.float64)
        vox = pmap.voxel_size_mm
        info["input_kind"] = "porosity map"
        if not np.all(np.isnan(data) | ((data >= 0) & (data < 1))):
            raise ValueError(
                f"{info['input']}: porosity map values must lie in [0, 1) (NaN outside)"
            )
        seg_mask = np.isfinite(data)
        pore = data
        grey = None
    else:
        vol = _lazy_volume(source, voxel_size)  # read lazily: only the layers' slices
        if threshold == "auto":
            threshold = BONE_HU if vol.meta.get("units") == "HU" else "otsu"
        vox = vol.voxel_size_mm
        pore = None
    nz = vol.shape[0] if pore is None else seg_mask.shape[0]
    h = layer_height if layer_height is not None else d
    n = layers
    if n is None:
        n = 2 if nz == 1 else max(2, int(round(nz * vox[0] * scale / h)))
    if n < 1:
        raise ValueError(f"--layers must be at least 1, got {n}")
    idx = np.minimum(nz - 1, ((np.arange(n) + 0.5) * nz / n).astype(int))
    info["slices"] = idx.tolist()
    info["slice_mapping"] = (
        f"layer i of {n} takes slice floor((i + 0.5) * {nz} / {n}) of the {nz}-slice stack "
        "(the slice at its height; a bi-layer is compared with the mean of its two slices)"
        if nz > 1
        else "every layer takes the single slice"
    )
    if pore is None:
        from scaffold.imaging.analysis import segment_slices

        seg = segment_slices(vol, idx, threshold=threshold, smooth_sigma=smooth, invert=invert)
        info.update(
            input_kind="image",
            units=vol.meta.get("units", ""),
            threshold=float(seg.threshold),
            threshold_method=seg.method,
            bone_fraction=float(seg.bone_fraction),
        )
        masks = seg.masks
        grey = seg.grey  # the file's dtype: 8- and 16-bit scans quantise by table
    else:
        masks = seg_mask[idx]
    pixel = (vox[1] * scale, vox[2] * scale)
    if grey is not None:
        # the part: the bone mask closed and filled at the printer's scale
        regions = np.stack([clean_mask(m, pixel_mm=pixel, options=options) for m in masks])
        if not regions.any():
            raise ValueError("the segmentation leaves no part to print (try --threshold)")
        from scaffold.imaging.porosity_map import porosity_map
        from scaffold.imaging.profiles import quantize

        values = quantize(grey, levels, mask=regions)  # design_from_slices reads float64
        window = window if window is not None else 8 * d
        window = max(window, 3 * max(pixel))
        pm = porosity_map(
            masks, (vox[0], vox[1], vox[2]), window_mm=window / scale, roi=regions, planar=True
        )
        image_porosity = pm.porosity  # float32, read per layer as float64
        info["window_mm"] = window
        part_masks = regions
    else:
        values = pore[idx]
        image_porosity = pore[idx]
        part_masks = np.stack([clean_mask(m, pixel_mm=pixel, options=options) for m in masks])
        if not part_masks.any():
            raise ValueError("the porosity map leaves no part to print (all NaN?)")
        info["window_mm"] = None
    return values, part_masks, image_porosity, vox, pixel, info


def _name(source) -> str:
    text = getattr(source, "source", "") or type(source).__name__
    return str(text)


def toolpath(
    source,
    *,
    nozzle: float,
    printer: str | PathLike = "marlin-pneumatic",
    at: tuple[float, float] | None = None,
    layers: int | None = None,
    layer_height: float | None = None,
    theta: float = 90.0,
    walk: float = 0.0,
    porosity_range: tuple[float, float] | None = None,
    spacing: str = "fit",
    max_gap: float | None = None,
    max_gap_change: float | None = None,
    compare_cells: int = 0,
    seed: int = 0,
    levels: int = 8,
    bezier_points: int = 4,
    bezier_mse: float = 0.05,
    profile_scope: str = "part",
    on_overlap: str = "clamp",
    window: float | None = None,
    threshold: str | float = "auto",
    invert: bool = False,
    smooth: float = 0.0,
    voxel_size: float | tuple[float, float, float] | None = None,
    scale: float = 1.0,
    close: float | None = None,
    min_hole: float | None = None,
    min_area: float | None = None,
    simplify: float | None = None,
    smooth_outline: float | None = None,
    progress: bool | Callable[[str], None] = True,
) -> PrintProgram:
    """Plan a porosity-driven bi-layer zigzag print from a CT image, STL-free
    (``scaffold toolpath``; Ahsan, Xie & Khoda).

    Parameters
    ----------
    source : path-like, Volume, LazyVolume or PorosityMap
        A CT image (anything :func:`load_volume` reads), a loaded volume, a porosity map
        ``.npz`` or a :class:`~scaffold.imaging.porosity_map.PorosityMap`.
    nozzle : float [mm]
        Strand diameter ``D``.
    printer : str or path-like
        Built-in profile name or a ``.toml`` file.
    at : (2,) float [mm], optional
        Bed position of the part's centre (default the bed's centre).
    layers : int, optional
        Layer count (default the stack's height / layer height).
    layer_height : float [mm], optional
        Default the nozzle ``D``.
    theta : float [deg]
        Angle between consecutive layers.
    walk : float [deg]
        First layer's walk direction (0 = x).
    porosity_range : (2,) float, optional
        Porosity of the top grey level (bone) and of level 0 (pore); default fitted.
    spacing : {'fit', 'paper', 'uniform'}
        Strand gaps: least porosity error, Algorithm 2 as published, or one gap.
    max_gap, max_gap_change : float [mm], optional
        Largest printable gap, largest change between neighbouring gaps.
    compare_cells : int
        Also report the mean % error of K random cells per design (Table 1).
    seed : int
    levels, bezier_points, bezier_mse
        Quantisation levels ``l``, Algorithm 1 segment size ``s`` and ``E_thr``.
    profile_scope : {'part', 'image'}
    on_overlap : {'clamp', 'raise'}
    window : float [mm], optional
        Image porosity-map window at print scale (default 8 D, at least 3 pixels).
    threshold : 'auto', 'otsu', 'gradient', 'multi-otsu:K' or float
        ``'auto'``: 200 HU for CT in Hounsfield units, else Otsu.
    invert : bool
    smooth : float [voxels]
    voxel_size : float or (3,) float [mm], optional
    scale : float
        Print scale factor (print mm per scan mm).
    close, min_hole, min_area, simplify, smooth_outline : float, optional
        Outline cleaning at print scale: closing radius [mm] (default 8 D), smallest kept hole
        and island [mm^2], simplification tolerance [mm] (D / 4), Gaussian sigma [mm] (a pixel).
    progress : bool or callable(str)

    Returns
    -------
    PrintProgram
        ``.gcode`` (text), ``.plan`` (JSON toolpath), ``.report``, ``.verify()``, ``.save()``.

    Examples
    --------
    >>> p = scaffold.toolpath("scan.tif", nozzle=0.25, layers=2, scale=40)  # doctest: +SKIP
    >>> p.save("part.gcode")  # doctest: +SKIP
    """
    import shapely

    from scaffold.api.progress import StageBar
    from scaffold.printer.contours import OutlineOptions, slice_outline
    from scaffold.printer.gcode import read_header, to_gcode
    from scaffold.printer.profiles import load_profile
    from scaffold.printer.spacing import GreyToPorosity, min_porosity
    from scaffold.printer.toolpath import design_from_slices

    t0 = time.perf_counter()
    profile = load_profile(printer)
    d = nozzle
    _positive("--nozzle", d, allow_none=False)
    _positive("--scale", scale, allow_none=False)
    _positive("--layer-height", layer_height)
    _positive("--window", window)
    _positive("--max-gap", max_gap)
    if max_gap is not None and max_gap < d:
        raise ValueError(f"--max-gap {max_gap:g} mm is below the strand diameter {d:g} mm")
    if max_gap_change is not None and not (math.isfinite(max_gap_change) and max_gap_change >= 0):
        raise ValueError(f"--max-gap-change must be a number of mm >= 0, got {max_gap_change}")
    if compare_cells < 0:
        raise ValueError(f"--compare-cells must be 0 or more cells, got {compare_cells}")
    if layers is not None and layers < 1:
        raise ValueError(f"--layers must be at least 1, got {layers}")
    if voxel_size is not None and np.ndim(voxel_size) == 1 and len(voxel_size) not in (1, 3):
        raise ValueError(f"--voxel-size takes 1 or 3 values, got {len(voxel_size)}")
    if np.ndim(voxel_size) == 1 and len(voxel_size) == 1:
        voxel_size = voxel_size[0]
    if isinstance(threshold, str):
        try:
            threshold = float(threshold)
        except ValueError:
            pass
    mapping = "fit"
    if porosity_range is not None:
        lo, hi = porosity_range
        mapping = GreyToPorosity(levels=levels, porosity_min=lo, porosity_max=hi)
    options = OutlineOptions(
        close_mm=8 * d if close is None else close,
        min_hole_mm2=(10 * d) ** 2 if min_hole is None else min_hole,
        min_area_mm2=(4 * d) ** 2 if min_area is None else min_area,
        simplify_mm=d / 4 if simplify is None else simplify,
        smooth_mm=0.0 if smooth_outline is None else smooth_outline,
    )
    with StageBar(3, desc="toolpath", enabled=progress) as step:
        step("reading and segmenting")
        values, masks, image_porosity, vox, pixel, info = _toolpath_inputs(
            source, voxel_size=voxel_size, threshold=threshold, smooth=smooth, invert=invert,
            layers=layers, layer_height=layer_height, scale=scale, levels=levels,
            window=window, options=options, d=d,
        )  # fmt: skip
        if smooth_outline is None:
            options = dataclasses.replace(options, smooth_mm=max(pixel))
        porous_map_input = info["input_kind"] == "porosity map"
        floor = min_porosity(theta=theta)

        def identity(p):
            return np.clip(np.asarray(p, dtype=np.float64), 0.0, 0.999)

        to_porosity = identity if porous_map_input else mapping
        # the masks are cleaned already (with these options): trace them as they are
        traced = [slice_outline(m, pixel_mm=pixel, options=options, cleaned=True) for m in masks]
        if all(o.is_empty for o in traced):
            raise ValueError("nothing to print: no outline is left after cleaning the slices")
        # place the part: centre of its outlines' bounding box (all layers) at `at` / bed centre
        bx0, by0, bx1, by1 = shapely.union_all([o for o in traced if not o.is_empty]).bounds
        cx, cy = 0.5 * (bx0 + bx1), 0.5 * (by0 + by1)
        centre = at or (
            0.5 * (profile.bed_x[0] + profile.bed_x[1]),
            0.5 * (profile.bed_y[0] + profile.bed_y[1]),
        )
        origin = (centre[1] - cy, centre[0] - cx)
        outlines = [shapely.affinity.translate(o, xoff=origin[1], yoff=origin[0]) for o in traced]
        step("planning strands")
        design = design_from_slices(
            values,
            masks,
            image_porosity,
            pixel_mm=pixel,
            origin_mm=origin,
            to_porosity=to_porosity,
            levels=levels,
            diameter=d,
            theta=theta,
            layer_height=layer_height,
            first_walk_deg=walk,
            z0=profile.bed_z[0],
            outline_options=options,
            outlines=outlines,
            profile_scope=profile_scope,
            bezier_points=bezier_points,
            bezier_mse=bezier_mse,
            on_overlap=on_overlap,
            spacing=spacing,
            max_gap=max_gap,
            max_gap_change=max_gap_change,
            compare_cells=compare_cells,
            seed=seed,
        )
        tp = design.toolpath
        step("writing G-code")
        dm = design.design_maps[np.isfinite(design.design_maps)]
        im = design.image_maps[np.isfinite(design.image_maps)]
        meta = {
            "input": Path(info["input"]).name,
            "scale": f"{scale:g}",
            "porosity_design_min": f"{dm.min():.4f}",
            "porosity_design_mean": f"{dm.mean():.4f}",
            "porosity_design_max": f"{dm.max():.4f}",
            "porosity_image_mean": f"{im.mean():.4f}",
            "spacing": spacing,
            "porosity_error_proposed_pct": f"{design.porosity_error_proposed:.2f}",
            "porosity_error_fit_pct": f"{design.porosity_error_fit:.2f}",
            "porosity_error_paper_pct": f"{design.porosity_error_paper:.2f}",
            "porosity_error_uniform_pct": f"{design.porosity_error_uniform:.2f}",
            "mapping": (
                "porosity map (identity)"
                if porous_map_input
                else f"grey level 0 -> {design.mapping.porosity_max:.4f}, level "
                f"{levels - 1} -> {design.mapping.porosity_min:.4f}, linear"
                + (" (fitted to the image)" if mapping == "fit" else "")
                + (
                    f"; bound active: {'; '.join(design.mapping_bounds)}"
                    if design.mapping_bounds
                    else ""
                )
            ),
        }
        text = to_gcode(tp, profile, metadata=meta)
        head = read_header(text)
    xmin, xmax, ymin, ymax, zmin, zmax = tp.bounds()
    report = {
        "input": info,
        "printer": profile.name,
        "nozzle_mm": d,
        "layer_height_mm": tp.layer_height_mm,
        "theta_deg": tp.theta_deg,
        "scale": scale,
        "pixel_mm": list(pixel),
        "layers": len(tp.layers),
        "paths": tp.path_count,
        "paths_per_layer": [len(layer.paths) for layer in tp.layers],
        "spacing_mm": [np.round(layer.spacings_mm, 5).tolist() for layer in tp.layers],
        "spacing": spacing,
        "porosity_error_proposed": design.porosity_error_proposed,
        "porosity_error_fit": design.porosity_error_fit,
        "porosity_error_paper": design.porosity_error_paper,
        "porosity_error_uniform": design.porosity_error_uniform,
        "fit_choice": list(design.fit_choice),
        "max_gap_mm": design.max_gap_mm,
        "max_gap_change_mm": design.max_gap_change_mm,
        "compare_cells": design.compare_cells,
        "uniform_porosity": design.uniform_porosity,
        "compared_pixels": design.compared_pixels,
        "porosity_design": {
            "min": float(dm.min()),
            "mean": float(dm.mean()),
            "max": float(dm.max()),
        },
        "porosity_image_mean": float(im.mean()),
        "porosity_reachable_min": floor,
        "mapping": meta["mapping"],
        "mapping_bounds_active": list(design.mapping_bounds),
        "bezier_segments": [[len(fx.segments), len(fy.segments)] for fx, fy in design.fits],
        "deposited_length_mm": tp.deposited_length_mm,
        "material_volume_mm3": tp.material_volume_mm3,
        "estimated_time_s": float(head["estimated_time_s"]),
        "bounds_mm": {"x": [xmin, xmax], "y": [ymin, ymax], "z": [zmin, zmax]},
        "program_bounds_mm": head["bounds_mm"],
        "valve_open": list(profile.valve_open),
        "valve_close": list(profile.valve_close),
        "crosslinker": {"mode": profile.crosslinker.mode, "dwell_s": profile.crosslinker.dwell_s},
        "time_s": time.perf_counter() - t0,
    }
    return PrintProgram(
        gcode=text,
        report=report,
        toolpath=tp,
        design=design,
        profile=profile,
        origin_mm=origin,
        pixel_mm=pixel,
        _plan_meta={**meta, "profile": profile.name},  # the plan is built when asked for
    )


# --------------------------------------------------------------------------------------------
# mechanics


def parse_load(text: str) -> tuple[str, str]:
    """``'compression:z'`` -> ``('compression', 'z')``; an axis alone means compression."""
    from scaffold.mechanics.elasticity import AXES, LOADS

    kind, sep, axis = str(text).strip().lower().rpartition(":")
    kind = kind if sep else "compression"
    if kind not in LOADS or axis not in AXES:
        raise ValueError(
            f"--load {text!r}: expected KIND:AXIS with KIND one of {', '.join(LOADS)} "
            f"and AXIS one of {', '.join(AXES)}"
        )
    return kind, axis


def lattice_domain_from_report(report: dict, path):
    """The uniform (Lattice, Domain) a generate report describes (``ValueError`` if none)."""
    from scaffold.design.specs import Domain, Lattice

    try:
        surface, kind = report["surface"], report["kind"]
        cell = report["cell_size_mm"]
        porosity = report["porosity_target"]
        shape, size = report["domain"]["shape"], report["domain"]["size_mm"]
    except (KeyError, TypeError):
        raise ValueError(
            f"{path} is not a generate report (needs surface, kind, cell_size_mm, domain, "
            "porosity_target)"
        ) from None
    if surface == "periodic":
        raise ValueError(
            f"{path}: a 'periodic' surface's terms are not in the report; analyse its STL instead"
        )
    if shape == "mesh":
        raise ValueError(f"{path}: a mesh-domain design cannot be rebuilt; analyse its STL")
    if not isinstance(porosity, (int, float)) or not isinstance(cell, (list, tuple)):
        raise ValueError(f"{path}: a graded design cannot be rebuilt uniformly; analyse its STL")
    return Lattice(surface=surface, kind=kind, porosity=float(porosity), cell_size=tuple(cell)), (
        Domain(shape=shape, size=tuple(size))
    )


def mechanics_versions() -> dict:
    """Versions of the packages a mechanics report depends on."""
    import scipy

    import scaffold
    from scaffold.runtime.device import warp

    return {
        "warp-scaffold": scaffold.__version__,
        "warp": warp().__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


def all_axes_moduli(result, model, material, **kwargs) -> dict:
    """The report's ``all_axes`` entry: Young's modulus [MPa] along x, y and z, ``result``'s
    axis from ``result`` and the other two solved with the same ``compress`` options."""
    from scaffold.mechanics.elasticity import compress

    moduli = {}
    for other in "xyz":
        r = result if other == result.axis else compress(model, material, axis=other, **kwargs)
        moduli[f"E_{other}_mpa"] = r.youngs_modulus_mpa
    return {"youngs_modulus_mpa": moduli}


def compression_report(result, model, material, *, extra=None) -> dict:
    """The JSON report of a compression check (``Stiffness.report``)."""
    from scaffold.mechanics.materials import CORTICAL_RANGE_MPA, TRABECULAR_RANGE_MPA

    e = result.youngs_modulus_mpa
    report = {
        "youngs_modulus_mpa": e,
        "relative_density": result.relative_density,
        "porosity": 1.0 - result.relative_density,
        "reaction_force_n": result.reaction_force_n,
        **result.stress_statistics(),
        "load": result.load,
        "axis": result.axis,
        "strain": result.strain,
        "strain_energy_mj": result.strain_energy_mj,
        "section_area_mm2": result.section_area_mm2,
        "length_mm": result.length_mm,
        "material": material.as_dict(),
        "model": {
            "name": model.name,
            "voxel_mm": model.voxel,
            "shape_zyx": list(model.shape),
            "solid_voxels": int(model.solid.sum()),
            "nodes": int(len(result.mesh.positions)),
            "dofs": int(3 * len(result.mesh.positions)),
        },
        "bone": {
            "trabecular_range_mpa": list(TRABECULAR_RANGE_MPA),
            "cortical_range_mpa": list(CORTICAL_RANGE_MPA),
            "within_trabecular": TRABECULAR_RANGE_MPA[0] <= e <= TRABECULAR_RANGE_MPA[1],
            "within_cortical": CORTICAL_RANGE_MPA[0] <= e <= CORTICAL_RANGE_MPA[1],
        },
        "boundary_conditions": "frictionless platens: normal displacement on both faces, "
        "two bottom nodes pinned laterally",
        "solver": {
            "name": result.solver,
            "iterations": result.iterations,
            "relative_residual": result.residual,
            **({"multigrid_levels": result.multigrid_levels} if result.multigrid_levels else {}),
        },
        "device": result.device,
        "timings_s": result.timings_s,
        "versions": mechanics_versions(),
    }
    if extra:
        report.update(extra)
    return report


def _voxel_model(design, *, voxel, periodic, coarsen_by, device):
    """A VoxelModel of what ``mechanics`` was given (see its docstring)."""
    import json

    from scaffold.mechanics.model import (
        DEFAULT_VOXELS_PER_CELL,
        VoxelModel,
        coarsen,
        voxelize_design,
        voxelize_mesh,
        voxelize_unit_cell,
    )

    if isinstance(design, VoxelModel):
        return design
    if isinstance(design, Scaffold):
        lat, dom = design.lattice, design.domain
        if lat.is_uniform and dom.shape != "mesh" and dom.shell == 0 and lat.surface != "periodic":
            # the design itself, as `scaffold mechanics report.json` rebuilds it
            v = voxel if voxel is not None else min(lat.cell_size) / DEFAULT_VOXELS_PER_CELL
            if periodic:
                return voxelize_unit_cell(lat, voxels_per_cell=round(min(lat.cell_size) / v),
                                          device=device)  # fmt: skip
            return voxelize_design(lat, dom, voxel=v, device=device)
        mesh = design.mesh
        v = voxel if voxel is not None else float(max(dom.size)) / 40
        model = voxelize_mesh(mesh.vertices, mesh.faces, voxel=v, device=device)
        return dataclasses.replace(model, periodic=periodic, name="graded scaffold mesh")
    if isinstance(design, (str, os.PathLike)):
        path = Path(design)
        if not path.is_file():
            raise ValueError(f"design file {path} does not exist")
        suffix = path.suffix.lower()
        if suffix == ".json":
            try:
                report = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path} is not valid JSON ({exc})") from None
            lattice, domain = lattice_domain_from_report(report, path)
            v = voxel if voxel is not None else min(lattice.cell_size) / DEFAULT_VOXELS_PER_CELL
            if periodic:
                per_cell = round(min(lattice.cell_size) / v)
                return voxelize_unit_cell(lattice, voxels_per_cell=per_cell, device=device)
            return voxelize_design(lattice, domain, voxel=v, device=device)
        if suffix in (".stl", ".ply", ".obj", ".off", ".3mf", ".glb"):
            import trimesh

            mesh = trimesh.load(path, force="mesh")
            if suffix == ".glb":
                mesh.apply_scale(1000.0)  # glTF's metres to mm
            if not len(mesh.faces):
                raise ValueError(f"{path} holds no triangles")
            if not mesh.is_watertight:
                raise ValueError(f"{path} is not a closed mesh (open edges); repair it first")
            v = voxel if voxel is not None else float(max(mesh.extents)) / 40
            model = voxelize_mesh(mesh.vertices, mesh.faces, voxel=v, device=device)
            return dataclasses.replace(model, periodic=periodic, name=path.name)
        if suffix in (".npy", ".npz"):
            if voxel is None:
                raise ValueError(f"{path}: a voxel volume needs --voxel MM (its voxel edge)")
            data = np.load(path, allow_pickle=False)
            if suffix == ".npz":
                keys = list(data.keys())
                if "solid" in keys:
                    data = data["solid"]
                elif len(keys) == 1:
                    data = data[keys[0]]
                else:
                    raise ValueError(f"{path} holds {keys}; name the volume 'solid'")
            model = VoxelModel(solid=data, voxel=voxel, periodic=periodic, name=path.name)
            return coarsen(model, coarsen_by)
        raise ValueError(
            f"cannot read {path}: expected .json (generate report), a mesh (.stl .ply .obj .off "
            ".3mf .glb) or .npy/.npz (voxels)"
        )
    solid = _host(design)
    if solid.ndim != 3:
        raise TypeError(
            "mechanics takes a Scaffold, a VoxelModel, a file or a [z, y, x] boolean array, got "
            f"{type(design).__name__} of {solid.ndim} dimensions"
        )
    if voxel is None:
        raise ValueError("a voxel array needs voxel=MM (its voxel edge)")
    return coarsen(VoxelModel(solid=solid, voxel=voxel, periodic=periodic, name="array"),
                   coarsen_by)  # fmt: skip


def mechanics(
    design,
    *,
    load: str = "compression:z",
    strain: float = 0.01,
    material="Ti6Al4V",
    voxel: float | None = None,
    coarsen: int = 1,
    all_axes: bool = False,
    drop_islands: bool = False,
    solver: str | None = None,
    tol: float = 1e-8,
    max_iter: int = 20000,
    device: str | None = None,
    progress: bool | Callable[[str], None] = True,
) -> Stiffness:
    """Voxel finite-element compression test of a design (``scaffold mechanics``).

    Parameters
    ----------
    design : Scaffold, VoxelModel, path-like or (Z, Y, X) bool array
        A :func:`generate` result (a uniform design is voxelised from its lattice at its target
        porosity, as ``scaffold mechanics report.json`` does; a graded or mesh-domain one from
        its mesh), a generate report ``.json``, a closed mesh file, a ``.npy``/``.npz`` voxel
        volume, or a solid-voxel array ``[z, y, x]`` (NumPy or Warp) with ``voxel``.
    load : str
        ``'compression:AXIS'`` or ``'tension:AXIS'``, AXIS one of x, y, z.
    strain : float
        Applied nominal strain (0.01 = 1 %).
    material : str or Material
        A named material (default Ti6Al4V) or ``'E=<MPa>,nu=<ratio>'``.
    voxel : float [mm], optional
        Analysis voxel (a design: cell size / 16; a mesh: longest edge / 40; required for an
        array or a ``.npy``).
    coarsen : int
        Merge ``N^3`` voxels of a voxel volume into one.
    all_axes : bool
        Also load along the other two axes (``report['all_axes']``).
    drop_islands : bool
        Remove solid pieces not connected to the load path instead of refusing.
    solver : str, optional
        Linear solver (default: the library's default for the device).
    tol, max_iter
        CG relative residual and iteration limit.
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}, optional
        Default: a Warp array's device, a Scaffold's own, else the CPU.
    progress : bool or callable(str)

    Returns
    -------
    Stiffness
        ``.youngs_modulus_mpa`` [MPa], ``.report``, ``.result`` (the full solve).

    Examples
    --------
    >>> k = scaffold.mechanics(s, voxel=0.3125)  # doctest: +SKIP
    >>> k.youngs_modulus_mpa  # doctest: +SKIP
    8813.1
    """
    from scaffold.api.progress import StageBar
    from scaffold.mechanics.elasticity import compress
    from scaffold.mechanics.materials import parse_material

    dev = _device_of(design, device)
    if device is None and isinstance(design, Scaffold):
        dev = design.report["device"]  # where the scaffold was made
    mat = parse_material(material)
    kind, axis = parse_load(load)
    if int(coarsen) != coarsen or coarsen < 1:
        raise ValueError(f"coarsen must be a whole number >= 1, got {coarsen!r}")
    with StageBar(5, desc="mechanics", enabled=progress) as step:
        step("voxelise")
        model = _voxel_model(design, voxel=voxel, periodic=False, coarsen_by=int(coarsen),
                             device=dev)  # fmt: skip
        kwargs = dict(
            strain=strain,
            load=kind,
            drop_islands=drop_islands,
            solver=solver,
            tol=tol,
            max_iter=max_iter,
            device=dev,
        )
        result = compress(model, mat, axis=axis, progress=step, **kwargs)
        extra = {}
        if all_axes:
            extra["all_axes"] = all_axes_moduli(result, model, mat, **kwargs)
    report = compression_report(result, model, mat, extra=extra)
    return Stiffness(result=result, model=model, material=mat, report=report)


# --------------------------------------------------------------------------------------------
# print


def job_profile(where, text: str, printer: str | None):
    """The profile to stream ``text`` with: ``printer`` or the one its header names; a job
    written for another profile (or with other valve commands) is refused."""
    from scaffold.printer.gcode import read_header, tool_valves
    from scaffold.printer.profiles import builtin_profiles, load_profile

    path = where
    header = read_header(text)
    named = header.get("profile")
    if printer is None:
        if named is not None and named not in builtin_profiles():
            raise ValueError(
                f"{path} was written for printer profile {named!r}, which is not built in; "
                "give its .toml file with --printer"
            )
        printer = named or "marlin-pneumatic"
    profile = load_profile(printer)
    if named is not None and named != profile.name:
        raise ValueError(
            f"{path} was written for printer profile {named!r} (its header says so), not "
            f"{profile.name!r}: its valve and pressure commands are another printer's; give "
            f"--printer {named} or leave --printer out"
        )
    if "valves" in header and header["valves"] != tool_valves(profile):
        raise ValueError(
            f"{path} was written with valve commands '{header['valves']}', but profile "
            f"{profile.source} now has '{tool_valves(profile)}'; write the job again "
            "(scaffold toolpath) for this profile"
        )
    return profile


def stream(
    program,
    port: str,
    *,
    printer: str | PathLike | None = None,
    baud: int = 115200,
    ok_timeout: float = 4.0,
    retries: int = 3,
    reconnect: float = 3.0,
    start_line: int | None = None,
    stop_after: int | None = None,
    progress: bool | Callable[[int, int], None] = True,
):
    """Stream a G-code program to a printer over serial, failing safe (``scaffold print``).

    Parameters
    ----------
    program : PrintProgram, str or path-like
        A :func:`toolpath` result, G-code text, or a ``.gcode`` file.
    port : str
        Serial device (``/dev/ttyUSB0``, ``COM3``), a pyserial URL (``socket://host:port``), or
        ``'virtual'`` for a dry run against the built-in virtual printer.
    printer : str or path-like, optional
        Profile (default: the one the job's header names, else ``marlin-pneumatic``); a job
        written for another profile is refused.
    baud : int
    ok_timeout : float [s]
        Wait this long for ``ok`` before recovering.
    retries : int
        Times one line may be sent again before stopping.
    reconnect : float [s]
        After a disconnect, keep reopening the port this long to send the safe state.
    start_line : int, optional
        Resume a stopped job from this job line (1-based; the report's ``not_executed_from``).
    stop_after : int, optional
        Stop safely after this many job lines (to rehearse a stop).
    progress : bool or callable(done, total)

    Returns
    -------
    dict
        The job report: ``finished``, ``executed``, ``stopped``, ``safe_state_acknowledged``,
        link statistics, and which lines ran.

    Raises
    ------
    PrinterError
        The printer could not be reached.
    ValueError
        Bad options, a job for another profile.
    """
    from scaffold.api.progress import CountBar
    from scaffold.printer.link import ModalState, PrinterLink, resume_commands
    from scaffold.printer.protocol import job_lines

    if baud <= 0:
        raise ValueError(f"baud rate must be positive, got {baud}")
    if ok_timeout <= 0:
        raise ValueError(f"ok_timeout must be positive seconds, got {ok_timeout}")
    if isinstance(program, PrintProgram):
        text, where = program.gcode, "the program"
    elif isinstance(program, str) and "\n" in program:
        text, where = program, "the G-code text"
    else:
        path = Path(program)
        if not path.is_file():
            raise ValueError(f"G-code file {path} does not exist")
        text, where = path.read_text(encoding="ascii"), str(path)
    job = job_lines(text)
    if not job:
        raise ValueError(f"{where} has no G-code commands (only comments or blank lines)")
    profile = job_profile(where, text, None if printer is None else str(printer))
    start, preamble = 0, []
    if start_line is not None:
        if not 1 <= start_line <= len(job):
            raise ValueError(f"start_line {start_line} is outside the job (job lines 1-{len(job)})")
        start = start_line - 1
        state = ModalState()
        for line in job[:start]:
            state.follow(line.command, profile)
        preamble = resume_commands(state, profile)
    if port == "virtual":
        from scaffold.printer.virtual import VirtualPrinter

        link = PrinterLink(
            VirtualPrinter(profile, time_scale=0.0).serial(),
            profile=profile,
            ok_timeout=ok_timeout,
            max_retries=retries,
        )
    else:
        link = PrinterLink.open(
            port,
            profile=profile,
            baud=baud,
            ok_timeout=ok_timeout,
            max_retries=retries,
            reconnect_s=reconnect,
        )
    try:
        link.connect()
        with CountBar(unit="line", enabled=progress) as bar:

            def tick(done: int, total: int) -> None:
                bar("printing", done, total)
                if stop_after is not None and done >= stop_after:
                    link.stop(f"stop_after {stop_after}")

            if stop_after == 0:
                link.stop("stop_after 0")
            report = link.run(job, start=start, preamble=preamble, progress=tick)
    finally:
        link.close()
    return {"port": port, "baud": baud, "printer": profile.name, **report.to_dict(job)}


# --------------------------------------------------------------------------------------------
# report


def report(*results, title: str = "warp-scaffold report", subtitle: str = "") -> Report:
    """One self-contained HTML page of results: a table for each, 3-D views of the part.

    Parameters
    ----------
    *results : Scaffold, Analysis, PrintProgram or Stiffness
        In the order shown. A Scaffold adds an interactive WebGL view of its mesh (decimated),
        a PrintProgram one of its toolpath layers.
    title, subtitle : str

    Returns
    -------
    Report
        ``.html`` (the page), ``.save(path)``.

    Examples
    --------
    >>> scaffold.report(s, a, p, k).save("report.html")  # doctest: +SKIP
    """
    from scaffold.io.html_report import Table, render_html
    from scaffold.io.viewer3d import mesh_view, toolpath_view

    kinds = (Scaffold, Analysis, PrintProgram, Stiffness)
    tables, views, keys = [], [], []
    for result in results:
        if not isinstance(result, kinds):
            raise TypeError(
                "report takes Scaffold, Analysis, PrintProgram and Stiffness results, got "
                f"{type(result).__name__}"
            )
        name = type(result).__name__
        tables.append(
            Table(title=name, headers=["", "value"], rows=[list(r) for r in result._rows()])
        )
        if isinstance(result, Scaffold):
            views.append(mesh_view(result.mesh, title="scaffold"))
            keys.append(("scaffold porosity (voxels)", f"{result.report['porosity_voxel']:.3f}"))
        elif isinstance(result, Analysis):
            keys.append(("scan BV/TV", f"{result['bv_tv']:.3f}"))
        elif isinstance(result, PrintProgram):
            views.append(toolpath_view(result.plan, title="toolpath layers"))
            keys.append(("print layers", str(result.report["layers"])))
        else:
            keys.append(("Young's modulus", f"{result.youngs_modulus_mpa:,.0f} MPa"))
    page = render_html(title=title, subtitle=subtitle, key_numbers=keys, tables=tables, views=views)
    return Report(html=page)
