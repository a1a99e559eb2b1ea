"""The bionic scaffold (Shi et al. 2018, section IV): the bone's envelope from a scan as
a hexahedral mesh, element porosity targets and cell sizes from the bone's porosity
and pore size, and the mapped scaffold generated in it.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from scaffold.mapping.hexmesh import (
    EDGES,
    HexMesh,
    _face_keys,
    adapt_to_size,
    boundary_nodes,
    box_face_constraints,
    element_quality,
    element_volumes,
    structured_lattice,
)
from scaffold.mapping.mapped import MappedDesign, _min_edge, finish_mapped, mapped_field
from scaffold.mapping.sampling import element_means, sample_volume

# --- the bionic scaffold (Shi et al. section IV) ----------------------------------------------

SHAPES = ("auto", "box", "envelope")
"""Outer shapes of a bionic scaffold: the scan's box, the bone's envelope, or chosen by fill."""

SURFACE_SMOOTHING = 3
"""Smoothing sweeps of an envelope mesh after its boundary nodes are projected onto the shape
(more sweeps even out the elements further but pull the surface nodes into flatter facets: on
a 5-element-wide ellipsoid, 3 sweeps lift the worst scaled Jacobian from 0.27 to 0.31 for 1 %
of volume)."""

FACE_BONE_FOR_BOX = 0.05
"""``shape='auto'`` takes the scan's box when bone covers at least this fraction of each of its
six faces (a region of interest cut from inside a bone), else the bone's envelope."""


def cut_from_bone(mask: np.ndarray) -> bool:
    """True when bone covers at least :data:`FACE_BONE_FOR_BOX` of every face of the volume."""
    faces = [mask[0], mask[-1], mask[:, 0], mask[:, -1], mask[:, :, 0], mask[:, :, -1]]
    return all(float(f.mean()) >= FACE_BONE_FOR_BOX for f in faces)


def bone_envelope(mask: np.ndarray, *, radius: int | None = None) -> np.ndarray:
    """The bone's outer shape: the mask closed by a ball and its holes filled.

    Parameters
    ----------
    mask : (Z, Y, X) bool
        True = bone.
    radius : int, optional
        Closing radius in voxels (default 5 % of the smallest dimension, at least 2).

    Returns
    -------
    (Z, Y, X) bool
        The largest connected piece of the closed, filled mask.
    """
    from scipy import ndimage
    from skimage.morphology import ball

    if radius is None:
        radius = max(2, round(0.05 * min(mask.shape)))
    r = int(radius)
    padded = np.pad(mask, r + 1)
    closed = ndimage.binary_closing(padded, structure=ball(r))[
        r + 1 : -r - 1, r + 1 : -r - 1, r + 1 : -r - 1
    ]
    filled = ndimage.binary_fill_holes(closed)
    labels, n = ndimage.label(filled)
    if n == 0:
        raise ValueError("the segmentation holds no bone; check --threshold / --invert")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def envelope_mesh(
    envelope: np.ndarray,
    voxel_size_mm,
    origin_mm,
    *,
    element_size: float,
    device: str = "cpu",
) -> HexMesh:
    """A hexahedral mesh filling a voxel shape, its boundary nodes on the shape's surface.

    A regular lattice of ``element_size`` covers the shape's box; elements whose centre lies in
    the shape are kept (the largest face-connected group); boundary nodes are then moved onto the
    surface along the signed distance's gradient (three Newton steps on the distance), and the
    move is halved around any element it would invert.

    Parameters
    ----------
    envelope : (Z, Y, X) bool
    voxel_size_mm, origin_mm : (3,) float [mm]
        ``(z, y, x)``; origin is the centre of voxel ``[0, 0, 0]``.
    element_size : float [mm]

    Returns
    -------
    HexMesh
    """
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    vox = np.asarray(voxel_size_mm, dtype=np.float64)
    org = np.asarray(origin_mm, dtype=np.float64)
    idx = np.argwhere(envelope)
    lo_zyx = org + (idx.min(axis=0) - 0.5) * vox
    hi_zyx = org + (idx.max(axis=0) + 0.5) * vox
    lo, hi = lo_zyx[::-1], hi_zyx[::-1]
    span = hi - lo
    n = np.maximum(1, np.round(span / element_size)).astype(int)
    lattice = structured_lattice(tuple(span), tuple(n), origin=tuple(lo))
    full = bool(envelope.all())
    if full:
        return HexMesh(
            points=lattice.points, cells=lattice.cells, source=f"box lattice {n[0]}x{n[1]}x{n[2]}"
        )
    # signed distance of the shape [mm], positive outside; padded so the outside reaches round
    pad = 2
    env = np.pad(envelope, pad)
    sdf = ndimage.distance_transform_edt(~env, sampling=vox) - ndimage.distance_transform_edt(
        env, sampling=vox
    )
    sdf = sdf - 0.5 * vox.min() * np.sign(sdf)  # the surface lies half a voxel off the centres
    sdf_origin = org - pad * vox
    grads = np.gradient(sdf, *vox)

    centres = lattice.corners.mean(axis=1)
    keep = sample_volume(sdf, vox, sdf_origin, centres) < 0
    if not keep.any():
        raise ValueError(
            f"no element of {element_size:g} mm fits inside the bone's shape; use smaller elements"
        )
    cells = lattice.cells[keep]
    keys, _ = _face_keys(cells)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    elem = np.repeat(np.arange(len(cells)), 6)
    order = np.argsort(inv, kind="stable")
    a, b = order[:-1], order[1:]
    same = inv[a] == inv[b]
    graph = coo_matrix(
        (np.ones(same.sum()), (elem[a][same], elem[b][same])), shape=(len(cells), len(cells))
    )
    _, labels = connected_components(graph, directed=False)
    cells = cells[labels == np.argmax(np.bincount(labels))]
    used, compact = np.unique(cells, return_inverse=True)
    mesh = HexMesh(
        points=lattice.points[used],
        cells=compact.reshape(-1, 8),
        source=f"envelope lattice of {len(cells)} elements",
    )
    on = boundary_nodes(mesh)
    start = mesh.points.copy()

    def project(p):
        for _ in range(3):
            q = p[on]
            d = sample_volume(sdf, vox, sdf_origin, q)
            g = np.stack(
                [sample_volume(grads[2 - c], vox, sdf_origin, q) for c in range(3)], axis=1
            )
            norm = np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            p[on] = q - d[:, None] * g / norm
        return p

    p = project(start.copy())
    # Smooth: boundary nodes slide towards the mean of their boundary neighbours and are put
    # back on the surface; inner nodes move to the mean of all their neighbours. This evens out
    # the staircase's corners, which the projection alone leaves sheared.
    edges = np.unique(np.sort(mesh.cells[:, EDGES].reshape(-1, 2), axis=1), axis=0)
    both = on[edges[:, 0]] & on[edges[:, 1]]
    nv = len(p)
    for _ in range(SURFACE_SMOOTHING):
        avg = np.empty_like(p)
        for sel, mask in ((edges[both], on), (edges, ~on)):
            a, b = sel[:, 0], sel[:, 1]
            cnt = np.bincount(a, minlength=nv) + np.bincount(b, minlength=nv)
            for c in range(3):
                s_c = np.bincount(a, p[b, c], nv) + np.bincount(b, p[a, c], nv)
                avg[mask, c] = (s_c / np.maximum(cnt, 1))[mask]
        p = project(0.5 * p + 0.5 * avg)
    # halve the move around elements it would fold, until none does
    for _ in range(10):
        moved = HexMesh(points=p, cells=mesh.cells, source=mesh.source)
        q = element_quality(moved, device=device)[:, 2]
        bad = q <= 0.05
        if not bad.any():
            return moved
        nodes = np.unique(mesh.cells[bad])
        p[nodes] = 0.5 * (p[nodes] + start[nodes])
    return HexMesh(points=p, cells=mesh.cells, source=mesh.source)


def smooth_pore_size(thickness: np.ndarray, pores: np.ndarray, voxel_size_mm, *, window_mm):
    """Local mean pore size [mm]: Gaussian-weighted mean of a pore local-thickness map over pore
    voxels (normalised convolution, sigma = window / 4); NaN where no pore is near."""
    from scipy import ndimage

    vox = np.asarray(voxel_size_mm, dtype=np.float64)
    sigma = np.maximum(window_mm / 4.0 / vox, 0.5)
    w = ndimage.gaussian_filter(pores.astype(np.float64), sigma, mode="nearest")
    v = ndimage.gaussian_filter(np.where(pores, thickness, 0.0), sigma, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(w > 1e-3, v / w, np.nan)


def pore_to_cell_ratio(surface: str, kind: str, porosity: float, terms: tuple = ()) -> float:
    """Mean pore size (local thickness of the void, volume-weighted) / cell size of a TPMS.

    Measured on a 3 x 3 x 3-cell sample at 16 voxels per cell with the level that gives
    ``porosity``; multiply by a cell size to get the pore size the cells make.
    """
    from scaffold.fields.calibration import calibrate, sample_unit_cell
    from scaffold.imaging.morphometry import local_thickness

    cal = calibrate(surface, kind, terms)
    values = np.tile(sample_unit_cell(surface, terms, 16), (3, 3, 3))
    if kind == "sheet":
        values = np.abs(values)
    void = values > cal.level_for(porosity)
    thick = local_thickness(void, 1.0 / 16)
    return float(thick[void].mean())


@dataclass(frozen=True)
class BionicResult:
    """What :func:`bionic_scaffold` made.

    Attributes
    ----------
    mesh : scaffold.geometry.mesh.Mesh
        The scaffold surface [mm].
    hex_mesh : HexMesh
        The mesh the cells were mapped into (targets in ``porosity``).
    report : dict
    bone_pore_sizes, scaffold_pore_sizes : (n,) float32 [mm]
        Local pore size of every pore voxel of the bone and of the scaffold.
    bone_slice, scaffold_slice : (ny, nx) int8
        The middle z section of each: 1 solid, 0 pore, -1 outside the shape / mesh.
    bone_extent, scaffold_extent : (4,) float [mm]
        ``(x_min, x_max, y_min, y_max)`` of the sections (for ``imshow``).
    """

    mesh: object
    hex_mesh: HexMesh
    report: dict = field(repr=False)
    bone_pore_sizes: np.ndarray = field(repr=False)
    scaffold_pore_sizes: np.ndarray = field(repr=False)
    bone_slice: np.ndarray = field(repr=False, default=None)
    scaffold_slice: np.ndarray = field(repr=False, default=None)
    bone_extent: tuple = (0.0, 1.0, 0.0, 1.0)
    scaffold_extent: tuple = (0.0, 1.0, 0.0, 1.0)


def bionic_scaffold(
    volume,
    *,
    threshold="otsu",
    smooth_sigma: float = 0.0,
    invert: bool = False,
    shape: str = "auto",
    elements: int | None = None,
    surface: str = "gyroid",
    kind: str = "network",
    window_mm: float | None = None,
    grading: bool = True,
    voxel: float | None = None,
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
) -> BionicResult:
    """The bionic scaffold of a CT volume (Shi et al. 2018, section IV).

    Segment the bone -> its outer shape (``shape``) -> local thickness of the pore space (pore
    size) and moving-window porosity -> a hex mesh filling the shape (boundary nodes on its
    surface), inner nodes moved so element size follows the local pore size -> per-element
    porosity targets = the bone's local porosity -> TPMS cells mapped into the elements -> a closed
    mesh, and a report comparing the scaffold's porosity and pore size with the bone's.

    Parameters
    ----------
    volume : scaffold.imaging.volume.Volume
        3-D CT (or already segmented) image [z, y, x].
    threshold, smooth_sigma, invert :
        As :func:`scaffold.imaging.segment.segment`.
    shape : {'auto', 'box', 'envelope'}
        The scaffold's outer shape: the scan's box, or :func:`bone_envelope`; ``'auto'`` takes
        the box for a region cut from inside a bone (:func:`cut_from_bone`).
    elements : int, optional
        Elements along the longest axis; default: element size = mean bone pore size /
        :func:`pore_to_cell_ratio`, so that the scaffold's pores are as large as the bone's.
    surface, kind : str
    window_mm : float [mm], optional
        Window of the porosity and pore-size maps (default two element sizes).
    grading : bool
        Move inner nodes by the pore size (otherwise a regular lattice).
    voxel : float [mm], optional
        Scaffold voxel (default element size / 24, and at least 8 voxels on the shortest edge).
    device : {'cpu', 'cuda', 'cuda:N', 'auto'}

    Returns
    -------
    BionicResult
    """
    from scaffold.fields.calibration import calibrate
    from scaffold.imaging.morphometry import local_thickness, thickness_stats
    from scaffold.imaging.porosity_map import porosity_map
    from scaffold.imaging.segment import segment
    from scaffold.runtime.device import resolve_device

    def stage(name):
        if progress is not None:
            progress(name)
        return time.perf_counter()

    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; valid: {', '.join(SHAPES)}")
    if volume.is_2d:
        raise ValueError("the bionic scaffold needs a 3-D CT volume, got a single slice")
    dev = resolve_device(device)
    design = MappedDesign(surface=surface, kind=kind)
    timings = {}

    t = stage("segment")
    seg = segment(volume, threshold=threshold, smooth_sigma=smooth_sigma, invert=invert)
    bone = seg.mask
    vox = tuple(float(v) for v in volume.voxel_size_mm)
    origin = tuple(float(v) for v in volume.origin_mm)
    used_shape = shape if shape != "auto" else ("box" if cut_from_bone(bone) else "envelope")
    envelope = np.ones_like(bone) if used_shape == "box" else bone_envelope(bone)
    fill = float(envelope.mean())
    timings["segment"] = time.perf_counter() - t

    t = stage("pore size")
    pores = envelope & ~bone
    if not pores.any():
        raise ValueError("the bone has no pore space inside its shape; nothing to imitate")
    thickness = local_thickness(pores, vox, device=dev)
    bone_ps = thickness_stats(thickness, pores)
    bone_porosity = float(pores.sum() / envelope.sum())
    timings["pore_size"] = time.perf_counter() - t

    cal = calibrate(surface, kind)
    lo_p, hi_p = cal.reachable
    extent = np.asarray(bone.shape[::-1]) * np.asarray(vox[::-1])  # x, y, z [mm]
    if elements is not None:
        if int(elements) != elements or elements < 1:
            raise ValueError(f"--elements must be a positive integer, got {elements!r}")
        element_size = float(extent.max() / elements)
    else:
        ratio = pore_to_cell_ratio(surface, kind, float(np.clip(bone_porosity, lo_p, hi_p)))
        element_size = bone_ps["mean_mm"] / ratio
        if element_size > extent.min() / 2:
            element_size = float(extent.min() / 2)
            warnings.warn(
                f"cells as large as the bone's pores need fewer than 2 elements across the scan; "
                f"using {element_size:.3g} mm elements (pores will be smaller than the bone's)",
                stacklevel=2,
            )
    window = float(window_mm) if window_mm is not None else 2.0 * element_size
    if not window > 0:
        raise ValueError(f"window must be positive, got {window_mm!r} mm")

    t = stage("maps")
    pmap = porosity_map(bone, vox, window_mm=window, roi=envelope, origin_mm=origin, device=dev)
    size_map = smooth_pore_size(thickness, pores, vox, window_mm=window)
    timings["maps"] = time.perf_counter() - t

    t = stage("hex mesh")
    mesh = envelope_mesh(envelope, vox, origin, element_size=element_size, device=dev)
    if grading and mesh.n_elements > 1:
        fixed = box_face_constraints(mesh) if used_shape == "box" else None
        mesh = adapt_to_size(
            mesh,
            lambda pts: np.maximum(sample_volume(size_map, vox, origin, pts), 1e-6),
            fixed=fixed,
            device=dev,
        )
    targets_raw = element_means(mesh, pmap.porosity, vox, origin)
    element_pore = element_means(mesh, size_map, vox, origin)
    element_edge = np.cbrt(element_volumes(mesh))
    targets = np.clip(targets_raw, lo_p, hi_p)
    clipped = int(np.sum(np.abs(targets - targets_raw) > 1e-9))
    if clipped:
        warnings.warn(
            f"{clipped} element(s) ask for a porosity a {surface} {kind} cannot reach; clipped "
            f"to {lo_p:.2f}-{hi_p:.2f}",
            stacklevel=2,
        )
    mesh = mesh.with_porosity(targets)
    timings["hex_mesh"] = time.perf_counter() - t

    edge = _min_edge(mesh)
    h = voxel if voxel is not None else min(element_size / 24, edge / 8)
    t = time.perf_counter()
    quality = element_quality(mesh, device=dev)  # checked (and warned about) in mapped_field
    mf = mapped_field(mesh, design, voxel=h, device=dev, progress=progress)
    timings["field"] = time.perf_counter() - t
    result = finish_mapped(
        mesh, design, mf, targets, quality=quality, timings=timings, device=dev, progress=progress
    )

    t = stage("compare")
    scaffold_pores = (mf.field > 0) & (mf.inside_fraction >= 0.5)
    s_thick = local_thickness(scaffold_pores, mf.grid.voxel, device=dev)
    scaffold_ps = thickness_stats(s_thick, scaffold_pores)
    timings["compare"] = time.perf_counter() - t

    rep = result.report
    achieved = np.array(
        [np.nan if e["achieved"] is None else e["achieved"] for e in rep["elements"]]
    )
    ok = np.isfinite(achieved)
    corr = (
        float(np.corrcoef(targets[ok], achieved[ok])[0, 1])
        if ok.sum() > 2 and np.std(targets[ok]) > 1e-9
        else None  # uniform targets: no correlation to speak of
    )
    report = {
        "input": volume.source,
        "voxel_size_mm_zyx": list(vox),
        "shape": used_shape,
        "envelope_fill_of_box": fill,
        "segmentation": {"threshold": float(seg.threshold), "method": seg.method},
        "element_size_mm": element_size,
        "window_mm": window,
        "grading": bool(grading),
        "bone": {
            "porosity": bone_porosity,
            "bv_tv": 1.0 - bone_porosity,
            "pore_size": bone_ps,
            "element_porosity_mean": float(np.mean(targets_raw)),
            "element_porosity_sd": float(np.std(targets_raw)),
        },
        "scaffold": {
            "porosity_voxel": rep["porosity_voxel"],
            "porosity_mesh": rep["porosity_mesh"],
            "pore_size": scaffold_ps,
            "element_porosity_mean": float(np.nanmean(achieved)),
            "element_porosity_sd": float(np.nanstd(achieved)),
            "watertight": rep["watertight"],
            "bodies": rep["bodies"],
            "triangles": rep["triangles"],
            "surface": surface,
            "kind": kind,
            "voxel_mm": rep["voxel_mm"],
        },
        "comparison": {
            "porosity_difference": rep["porosity_voxel"] - bone_porosity,
            "pore_size_mean_ratio": scaffold_ps["mean_mm"] / bone_ps["mean_mm"],
            "pore_size_d50_ratio": scaffold_ps["d50_mm"] / bone_ps["d50_mm"],
            "element_porosity_correlation": corr,
            "element_size_pore_size_correlation": (
                float(np.corrcoef(element_edge, element_pore)[0, 1])
                if mesh.n_elements > 2
                and np.std(element_pore) > 1e-12
                and np.std(element_edge) > 1e-12
                else None
            ),
            "elements_clipped_to_reachable": clipped,
        },
        "hex_mesh": rep["hex_mesh"],
        "elements": rep["elements"],
        "element_error_max": rep["element_error_max"],
        "element_error_worst": rep["element_error_worst"],
        "device": rep["device"],
        "timings_s": timings,
        "versions": rep["versions"],
    }
    # middle z sections of bone and scaffold, at the same height
    kz = bone.shape[0] // 2
    z_mm = origin[0] + kz * vox[0]
    bone_slice = np.where(envelope[kz], bone[kz].astype(np.int8), np.int8(-1))
    ny, nx = bone.shape[1:]
    bone_extent = (
        origin[2] - vox[2] / 2,
        origin[2] + (nx - 0.5) * vox[2],
        origin[1] - vox[1] / 2,
        origin[1] + (ny - 0.5) * vox[1],
    )
    g = mf.grid
    iz = int(np.clip(round((z_mm - g.origin[2]) / g.voxel), 0, g.shape[0] - 1))
    scaffold_slice = np.where(
        mf.inside_fraction[iz] >= 0.5, (mf.field[iz] <= 0).astype(np.int8), np.int8(-1)
    )
    scaffold_extent = (
        g.origin[0] - g.voxel / 2,
        g.origin[0] + (g.shape[2] - 0.5) * g.voxel,
        g.origin[1] - g.voxel / 2,
        g.origin[1] + (g.shape[1] - 0.5) * g.voxel,
    )
    return BionicResult(
        mesh=result.mesh,
        hex_mesh=mesh,
        report=report,
        bone_pore_sizes=thickness[pores].astype(np.float32),
        scaffold_pore_sizes=s_thick[scaffold_pores].astype(np.float32),
        bone_slice=bone_slice,
        scaffold_slice=scaffold_slice,
        bone_extent=bone_extent,
        scaffold_extent=scaffold_extent,
    )
