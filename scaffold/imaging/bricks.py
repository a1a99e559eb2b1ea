"""Brick-wise analysis: a scan too big for memory measured z-brick by z-brick, exactly.

A brick is a run of whole z-slices ``[z0, z1)`` (its *core*) read with a *halo* of slices on
each side. Every measure of :func:`scaffold.imaging.analysis.analyze` is split so that the
bricks' parts add up to the whole volume's answer, whatever the brick size:

* per-slice measures (BV, TV, MTPT, TN, GLCM) are computed on the core slices;
* the Euler characteristic and the bone surface are sums over 2x2x2 windows: each window is
  owned by the brick holding its lower slice, and its contribution is a table lookup on its
  8-bit configuration (:func:`euler_table`, :func:`surface_table`);
* the mean intercept lengths count voxel pairs along the 13 lattice directions, each pair owned
  by the brick holding its lower end;
* bone components (26-connected) and pore connectivity (6-connected, reaching the outside) are
  labelled per brick and joined over the shared faces by a connected-components pass on the
  label graph;
* Gaussian smoothing and the porosity map's window read their reach from the halo;
* local thickness reads a halo as wide as the largest sphere can reach (see
  :mod:`scaffold.imaging.thickness`).

Bricks are planned from a memory budget (:func:`plan_bricks`); a budget too small for one
slice and its halos is refused with the numbers.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from scaffold.imaging.volume import LazyVolume

MEASURE_BYTES_PER_VOXEL = 40
"""Host memory of the measure pass per slab voxel: the grey slab as float32 and its smoothed
copy, masks, 2x2x2 codes, two label arrays (int32) and SciPy's temporaries."""


@dataclass(frozen=True)
class Brick:
    """Core slices ``[z0, z1)`` of brick ``index``."""

    index: int
    z0: int
    z1: int

    def reach(self, halo: int, nz: int) -> tuple[int, int]:
        """Slices ``[a, b)`` of the core with ``halo`` slices each side, clipped to the volume."""
        return max(0, self.z0 - halo), min(nz, self.z1 + halo)


def plan_bricks(
    shape: tuple[int, int, int],
    *,
    budget_bytes: float,
    bytes_per_voxel: float,
    halo: int,
    core_slices: int | None = None,
    halo_bytes_per_voxel: float | None = None,
) -> list[Brick]:
    """Z-bricks whose slab (core and ``halo`` slices each side) fits ``budget_bytes``.

    ``core_slices`` forces the core's height instead (tests, tuning). A halo slice costs
    ``halo_bytes_per_voxel`` per voxel where given (halos only read), else as a core slice.

    Raises
    ------
    ValueError
        If not even one core slice with its halos fits, saying what would.
    """
    nz, ny, nx = shape
    if core_slices is not None:
        core = max(1, int(core_slices))
        return [Brick(i, z, min(z + core, nz)) for i, z in enumerate(range(0, nz, core))]
    slice_bytes = float(ny) * float(nx) * float(bytes_per_voxel)
    halo_bytes = slice_bytes
    if halo_bytes_per_voxel is not None:
        halo_bytes = float(ny) * float(nx) * float(halo_bytes_per_voxel)
    if nz * slice_bytes <= budget_bytes:
        return [Brick(0, 0, nz)]
    core = int((budget_bytes - 2 * halo * halo_bytes) // slice_bytes)
    if core < 1:
        need = slice_bytes + 2 * min(halo, nz) * halo_bytes
        raise ValueError(
            f"a memory budget of {budget_bytes / 1e9:.3g} GB is too small for one brick: one "
            f"{ny} x {nx} slice with its halo of {halo} slice{'s' if halo != 1 else ''} each side "
            f"needs "
            f"{need / 1e9:.3g} GB; give --max-memory {math.ceil(need / 1e8) / 10:g} or more"
        )
    # equal bricks (the last no smaller than needed): the plan depends on the budget only
    count = -(-nz // core)
    core = -(-nz // count)
    return [Brick(i, z, min(z + core, nz)) for i, z in enumerate(range(0, nz, core))]


# --- 2x2x2 window tables -------------------------------------------------------------------


def window_codes(m: np.ndarray) -> np.ndarray:
    """8-bit code of every 2x2x2 window of a boolean array.

    Bit ``4 dz + 2 dy + dx`` holds ``m[z + dz, y + dy, x + dx]``; the result has one fewer
    entry than ``m`` along each axis.
    """
    m = np.asarray(m, dtype=np.uint8)
    code = np.zeros(tuple(n - 1 for n in m.shape), dtype=np.uint8)
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                part = m[dz : dz + code.shape[0], dy : dy + code.shape[1], dx : dx + code.shape[2]]
                code |= part << np.uint8(4 * dz + 2 * dy + dx)
    return code


def _bits(code: int) -> np.ndarray:
    """The (2, 2, 2) bool window of ``code`` (see :func:`window_codes`)."""
    return np.array([(code >> b) & 1 for b in range(8)], dtype=bool).reshape(2, 2, 2)


@functools.cache
def euler_table() -> np.ndarray:
    """Euler-characteristic contribution of each 2x2x2 window (26-connected foreground).

    The foreground is the union of closed unit cubes (so cubes touching at a corner are
    connected: 26-connectivity). Each lattice corner owns itself, the three edges and three
    faces leaving it towards +x, +y, +z and the cube above it; the window of the 8 voxels
    around the corner tells which of these belong to the union. chi = V - E + F - C summed over
    all corners of the volume padded by one voxel.
    """
    table = np.zeros(256, dtype=np.int64)
    for code in range(256):
        b = _bits(code)
        v = int(b.any())
        e = int(b[:, :, 1].any()) + int(b[:, 1, :].any()) + int(b[1, :, :].any())
        f = int(b[:, 1, 1].any()) + int(b[1, :, 1].any()) + int(b[1, 1, :].any())
        table[code] = v - e + f - int(b[1, 1, 1])
    return table


@functools.cache
def surface_table(voxel_size_mm: tuple[float, float, float]) -> np.ndarray:
    """Marching-cubes area [mm^2] (level 0.5, scikit-image's Lewiner cases) of each window.

    On a binary image every vertex sits at an edge midpoint and each cube's triangles depend on
    its own 8 corners only, so the surface is a sum of per-window areas: the same total as
    :func:`skimage.measure.marching_cubes` on the whole image, to rounding.
    """
    from skimage.measure import marching_cubes, mesh_surface_area

    table = np.zeros(256, dtype=np.float64)
    for code in range(1, 255):
        cube = _bits(code).astype(np.float32)
        verts, faces, _, _ = marching_cubes(
            cube, level=0.5, spacing=voxel_size_mm, allow_degenerate=False
        )
        table[code] = mesh_surface_area(verts, faces)
    return table


_POPCOUNT = np.array([bin(c).count("1") for c in range(256)], dtype=np.int64)


# --- the measure pass ------------------------------------------------------------------------


@dataclass
class SlabInput:
    """What every brick task needs (picklable: it travels to Dask workers).

    ``threshold`` is the grey value, ``bone_above`` its side; ``grey_range`` the ROI's raw
    (unsmoothed) range the GLCM is quantised over; ``map_half`` the porosity map's half-widths
    (voxels, z y x) or None.
    """

    volume: LazyVolume
    roi: LazyVolume | None
    smooth_sigma: float
    threshold: float
    bone_above: bool
    grey_range: tuple[float, float]
    glcm_levels: int
    glcm_distances: tuple
    glcm_angles: tuple
    map_half: tuple[int, int, int] | None
    device: str = "cpu"
    map_stride: int = 1

    @property
    def smooth_reach(self) -> int:
        """Slices the Gaussian reaches (SciPy's default truncation, 4 sigma)."""
        return int(4.0 * self.smooth_sigma + 0.5) if self.smooth_sigma > 0 else 0

    def roi_slab(self, a: int, b: int) -> np.ndarray:
        """ROI of slices ``[a, b)`` (all True without an ROI)."""
        shape = (b - a, *self.volume.shape[1:])
        if self.roi is None:
            return np.ones(shape, dtype=bool)
        return self.roi.slab(a, b) != 0

    def grey(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed float32 grey values of slices ``[a, b)`` (exact there: read with the halo
        the Gaussian needs) and the same slices as read, in the file's dtype."""
        nz = self.volume.shape[0]
        r = self.smooth_reach
        ra, rb = max(0, a - r), min(nz, b + r)
        raw = self.volume.slab(ra, rb)
        img = raw.astype(np.float32)
        if self.smooth_sigma > 0:
            from scipy import ndimage

            s = self.smooth_sigma
            img = ndimage.gaussian_filter(img, sigma=(0.0, s, s) if nz == 1 else s)
        return img[a - ra : b - ra], raw[a - ra : b - ra]

    def segment(self, img: np.ndarray) -> np.ndarray:
        """Bone of grey values (float32, or integers of 16 bits or less as read): the
        threshold's side, compared in float32 (exact for those integers)."""
        side = np.greater if self.bone_above else np.less_equal
        return side(img, np.float32(self.threshold), signature=(np.float32, np.float32, np.bool_))

    def to_segment(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(values :meth:`segment` takes, values as read) of slices ``[a, b)``.

        An unsmoothed scan of integers of 16 bits or less is segmented as read
        (:meth:`segment` casts in its loop): the same answer as its float32 grey values,
        without a float copy of the slab; other scans give :meth:`grey`'s values."""
        dt = np.dtype(self.volume.dtype)
        if self.smooth_sigma == 0 and dt.kind in "ui" and dt.itemsize <= 2:
            raw = self.volume.slab(a, b)
            return raw, raw
        return self.grey(a, b)

    def bone(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(segmentation, ROI) of slices ``[a, b)``; the segmentation is not cut to the ROI."""
        values, _ = self.to_segment(a, b)
        return self.segment(values), self.roi_slab(a, b)


@dataclass
class BrickMeasures:
    """A brick's additive parts (see the module docstring)."""

    brick: Brick
    bone: np.ndarray  # per core slice: bone voxels in the ROI
    roi: np.ndarray  # per core slice: ROI voxels
    mtpt: list = field(default_factory=list)
    tn: list = field(default_factory=list)
    tn_centroids: list = field(default_factory=list)
    glcm: dict | None = None
    euler_codes: np.ndarray | None = None
    surface_codes: np.ndarray | None = None
    mil_pairs: np.ndarray | None = None
    mil_crossings: np.ndarray | None = None
    bone_labels: int = 0
    bone_faces: tuple | None = None  # (first slice labels, last slice labels)
    pore_labels: int = 0
    pore_faces: tuple | None = None
    pore_sizes: np.ndarray | None = None
    pore_open: np.ndarray | None = None
    porosity_map: np.ndarray | None = None
    porosity_slices: np.ndarray | None = None


def measure_brick(brick: Brick, *, inp: SlabInput, three_d: bool) -> BrickMeasures:
    """Every additive measure of one brick (a task: runs on a Dask worker as well)."""
    from scipy import ndimage

    from scaffold.imaging import morphometry as morph
    from scaffold.imaging.profiles import quantize
    from scaffold.imaging.texture import glcm_features

    vol = inp.volume
    nz = vol.shape[0]
    vox = vol.voxel_size_mm
    z0, z1 = brick.z0, brick.z1
    hz = inp.map_half[0] if inp.map_half is not None else 0
    a, b = brick.reach(max(1, hz), nz)
    img, raw = inp.to_segment(a, b)  # one read of the slab: segmented, and quantised (GLCM)
    mask, roi = inp.segment(img), inp.roi_slab(a, b)
    del img
    everywhere = inp.roi is None or bool(roi.all())  # no ROI: skip the masks' & roi
    c0, c1 = z0 - a, z1 - a  # core inside the slab
    core_bone = mask[c0:c1] if everywhere else mask[c0:c1] & roi[c0:c1]
    out = BrickMeasures(
        brick=brick,
        bone=np.count_nonzero(core_bone, axis=(1, 2)).astype(np.int64),
        roi=np.count_nonzero(roi[c0:c1], axis=(1, 2)).astype(np.int64),
    )
    out.mtpt = morph.slab_mtpt(core_bone, vox[1:]).tolist()
    out.tn, out.tn_centroids = morph.slab_regions(core_bone, z0, vox, origin_mm=vol.origin_mm)
    q = quantize(raw[c0:c1], inp.glcm_levels, value_range=inp.grey_range)
    out.glcm = glcm_features(
        q,
        levels=inp.glcm_levels,
        distances=inp.glcm_distances,
        angles=inp.glcm_angles,
        mask=roi[c0:c1],
    )
    del raw, q
    if inp.map_half is not None:
        from scaffold.imaging.porosity_map import window_fraction

        s = inp.map_stride
        first = (-z0) % s  # the map keeps the slices z % s == 0, every s-th row and column
        rows = (slice(None, None, s), slice(None, None, s))
        out.porosity_map = window_fraction(
            ~mask, inp.map_half, roi=roi, device=inp.device, at=(slice(c0 + first, c1, s), *rows)
        )
        planar = (0, inp.map_half[1], inp.map_half[2])
        out.porosity_slices = window_fraction(
            ~mask[c0 + first : c1 : s], planar, roi=roi[c0 + first : c1 : s], device=inp.device,
            at=(slice(None), *rows),
        )  # fmt: skip
    if not three_d:
        return out
    bone = mask if everywhere else mask & roi
    # 2x2x2 windows with lower slice z0 - 1 .. z1 - 2 (and Z - 1 for the last brick), on the
    # volume padded by one empty voxel all round (Euler characteristic)
    lo = z0 - 1
    hi = z1 + 1 if z1 == nz else z1
    pad = np.zeros((hi - lo, bone.shape[1] + 2, bone.shape[2] + 2), dtype=bool)
    s0, s1 = max(lo, 0), min(hi, nz)
    pad[s0 - lo : s1 - lo, 1:-1, 1:-1] = bone[s0 - a : s1 - a]
    out.euler_codes = np.bincount(window_codes(pad).ravel(), minlength=256).astype(np.int64)
    del pad
    # surface: windows (cells) with lower slice z0 .. min(z1, Z - 1) - 1, all corners in the ROI
    e1 = min(z1, nz - 1)
    if e1 > z0:
        cell_bone = bone[c0 : e1 - a + 1]
        codes = window_codes(cell_bone)
        if not everywhere:
            codes = codes[window_codes(roi[c0 : e1 - a + 1]) == 255]
        out.surface_codes = np.bincount(codes.ravel(), minlength=256).astype(np.int64)
        del codes
    else:
        out.surface_codes = np.zeros(256, np.int64)
    # intercepts: pairs (p, p + d) with p in the core, both in the ROI
    pairs, cross = [], []
    last = min(z1 + 1, nz) - a
    for d in morph.LATTICE_DIRECTIONS:
        m0, m1 = morph._shifted_pairs(bone[c0:last], d)
        n_lo = c1 - c0 if d[0] == 0 else min(c1 - c0, last - c0 - 1)
        if everywhere:  # every pair is in the ROI
            pairs.append(m0[:n_lo].size)
            cross.append(np.count_nonzero(m0[:n_lo] != m1[:n_lo]))
            continue
        r0, r1 = morph._shifted_pairs(roi[c0:last], d)
        both = r0[:n_lo] & r1[:n_lo]
        pairs.append(np.count_nonzero(both))
        cross.append(np.count_nonzero((m0[:n_lo] != m1[:n_lo]) & both))
    out.mil_pairs = np.asarray(pairs, np.int64)
    out.mil_crossings = np.asarray(cross, np.int64)
    # components: bone 26-connected, pores 6-connected, labelled on the core
    lab, n = ndimage.label(core_bone, structure=np.ones((3, 3, 3), dtype=bool))
    out.bone_labels = int(n)
    out.bone_faces = (lab[0].copy(), lab[-1].copy())
    del lab
    pores = ~mask if everywhere else ~mask & roi
    lab, n = ndimage.label(pores[c0:c1])
    out.pore_labels = int(n)
    out.pore_faces = (lab[0].copy(), lab[-1].copy())
    out.pore_sizes = np.bincount(lab.ravel(), minlength=n + 1).astype(np.int64)
    out.pore_open = _open_pores(lab, n, pores[c0:c1], roi, everywhere, a, z0, z1, nz)
    return out


def _open_pores(lab, n, pores, roi, everywhere, a, z0, z1, nz) -> np.ndarray:
    """(n + 1,) bool: pore labels with a voxel whose 6-neighbour is outside the ROI or the
    volume (label 0 never). Without an ROI those are the labels on the volume's faces."""
    opened = np.zeros(n + 1, dtype=bool)
    if everywhere:
        faces = [lab[:, 0], lab[:, -1], lab[:, :, 0], lab[:, :, -1]]
        faces += [lab[0]] if z0 == 0 else []
        faces += [lab[-1]] if z1 == nz else []
        for f in faces:
            opened[f] = True
        opened[0] = False
        return opened
    c0, c1 = z0 - a, z1 - a
    ra, rb = max(z0 - 1, 0), min(z1 + 1, nz)
    ext = np.zeros((c1 - c0 + 2, roi.shape[1] + 2, roi.shape[2] + 2), dtype=bool)
    ext[ra - (z0 - 1) : rb - (z0 - 1), 1:-1, 1:-1] = roi[ra - a : rb - a]
    outside = ~ext
    near = (
        outside[:-2, 1:-1, 1:-1]
        | outside[2:, 1:-1, 1:-1]
        | outside[1:-1, :-2, 1:-1]
        | outside[1:-1, 2:, 1:-1]
        | outside[1:-1, 1:-1, :-2]
        | outside[1:-1, 1:-1, 2:]
    )
    opened[np.unique(lab[near & pores])] = True
    opened[0] = False
    return opened


def join_components(
    counts: list[int], faces: list[tuple], *, diagonal: bool
) -> tuple[int, np.ndarray, np.ndarray]:
    """Join per-brick labels across the shared faces of consecutive bricks.

    Parameters
    ----------
    counts : list of int
        Labels of each brick (``1 .. n``; 0 = background).
    faces : list of (first, last) int arrays
        Each brick's labels on its first and last core slice.
    diagonal : bool
        26-connectivity (neighbours across the face within one voxel in y and x) rather than 6.

    Returns
    -------
    components : int
    base : (bricks,) int64
        Offset of each brick's labels in the global numbering (label ``l`` of brick ``i`` is
        ``base[i] + l - 1``).
    component_of : (sum(counts),) int64
        Component index of every global label.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    base = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    total = int(sum(counts))
    if total == 0:
        return 0, base, np.zeros(0, np.int64)
    rows, cols = [], []
    shifts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)] if diagonal else [(0, 0)]
    for i in range(len(counts) - 1):
        top, bottom = faces[i][1], faces[i + 1][0]
        ny, nx = top.shape
        for dy, dx in shifts:
            t = top[max(0, -dy) : ny - max(0, dy), max(0, -dx) : nx - max(0, dx)]
            u = bottom[max(0, dy) : ny - max(0, -dy), max(0, dx) : nx - max(0, -dx)]
            both = (t > 0) & (u > 0)
            rows.append(base[i] + t[both].astype(np.int64) - 1)
            cols.append(base[i + 1] + u[both].astype(np.int64) - 1)
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(total, total))
    n, comp = connected_components(graph, directed=False)
    return int(n), base, comp.astype(np.int64)


def run_tasks(fn, items, *, client=None, threads: int = 1, **kwargs):
    """``fn(item, **kwargs)`` for each item, in order: here (``threads`` at a time), or as
    tasks on a Dask cluster."""
    items = list(items)
    if client is not None:
        futures = client.map(fn, items, pure=False, **kwargs)
        return (f.result() for f in futures)
    if threads <= 1 or len(items) <= 1:
        return (fn(item, **kwargs) for item in items)
    return _threaded(fn, items, min(int(threads), len(items)), kwargs)


def _threaded(fn, items, threads, kwargs):
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        yield from pool.map(lambda item: fn(item, **kwargs), items)


@dataclass
class GreyPart:
    """A brick's grey-value statistics (pass 1)."""

    raw_min: float
    raw_max: float
    roi_voxels: int
    roi_min: float  # raw values in the ROI (+inf / -inf when the core holds no ROI voxel)
    roi_max: float
    smooth_min: float  # smoothed float32 values in the ROI
    smooth_max: float
    uniques: tuple | None = None  # (values, counts) of the float32 ROI values, when asked


def grey_brick(brick: Brick, *, inp: SlabInput, uniques: bool) -> GreyPart:
    """Ranges (and optionally the distinct values) of one brick's grey values."""
    img, raw = inp.grey(brick.z0, brick.z1)
    roi = inp.roi_slab(brick.z0, brick.z1)
    inside = raw[roi]
    vals = img[roi]
    part = GreyPart(
        raw_min=float(raw.min()),
        raw_max=float(raw.max()),
        roi_voxels=int(inside.size),
        roi_min=float(inside.min()) if inside.size else math.inf,
        roi_max=float(inside.max()) if inside.size else -math.inf,
        smooth_min=float(vals.min()) if vals.size else math.inf,
        smooth_max=float(vals.max()) if vals.size else -math.inf,
    )
    if uniques:
        v, c = np.unique(vals, return_counts=True)
        part.uniques = (v, c.astype(np.int64))
    return part


def histogram_brick(brick: Brick, *, inp: SlabInput, lo, hi, bins: int) -> np.ndarray:
    """Counts of the smoothed float32 ROI values in ``bins`` equal bins over ``[lo, hi]``
    (:func:`scaffold.imaging.segment.threshold_histogram`: the bricks' counts add up to the
    whole volume's)."""
    from scaffold.imaging.segment import threshold_histogram

    img, _ = inp.grey(brick.z0, brick.z1)
    vals = img[inp.roi_slab(brick.z0, brick.z1)]
    return threshold_histogram(vals, value_range=(lo, hi), bins=bins)[0].astype(np.int64)


def bone_count_brick(brick: Brick, *, inp: SlabInput) -> int:
    """Voxels of the brick's core segmented as bone, inside the ROI."""
    mask, roi = inp.bone(brick.z0, brick.z1)
    return int(np.count_nonzero(mask & roi))
