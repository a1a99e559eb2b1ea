"""Segmented slice -> the layer's outline: shapely polygons with holes, in millimetres.

A slice mask (True = the part) is cleaned at the scale the printer can resolve (closing across
gaps narrower than a few strands, filling holes and dropping islands below an area), traced at
the 0.5 level with marching squares (:func:`skimage.measure.find_contours`'s contours, found in
arrays by :func:`trace_contours`), and the rings are combined by the even-odd rule into
polygons with holes (shapely). Coordinates: ``x`` along the image columns, ``y`` along its
rows, ``x = origin_x + scale * col * pixel_x`` (pixel centres), the volume's own axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class OutlineOptions:
    """How a slice mask becomes a printable outline (all lengths in mm at print scale).

    Attributes
    ----------
    close_mm : float
        Radius of a morphological closing: gaps and pores narrower than about twice this are
        filled, so the outline is the part rather than its trabeculae. 0 = none.
    min_hole_mm2 : float
        Holes with a smaller area are filled (kept as holes from this size up).
    min_area_mm2 : float
        Islands with a smaller area are dropped.
    smooth_mm : float
        Gaussian smoothing (sigma) of the mask before tracing; 0 = none.
    simplify_mm : float
        Douglas-Peucker tolerance of the traced rings; 0 = none.
    """

    close_mm: float = 0.0
    min_hole_mm2: float = 0.0
    min_area_mm2: float = 0.0
    smooth_mm: float = 0.0
    simplify_mm: float = 0.0

    def __post_init__(self):
        for name in ("close_mm", "min_hole_mm2", "min_area_mm2", "smooth_mm", "simplify_mm"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"outline option {name} must be a number >= 0, got {v!r}")


def _components_below(mask: np.ndarray, max_pixels: float, *, drop_border: bool) -> np.ndarray:
    """Pixels of the connected components of ``mask`` smaller than ``max_pixels``."""
    from scipy import ndimage

    labels, n = ndimage.label(mask)
    if n == 0:
        return np.zeros_like(mask)
    sizes = np.bincount(labels.ravel())
    small = sizes < max_pixels
    small[0] = False
    if drop_border:
        border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
        small[border] = False
    if not small.any():  # nothing to change (a cleaned mask): no per-pixel lookup
        return np.zeros_like(mask)
    return small[labels]


def _disc_rows(radius: float, pixel_mm: tuple[float, float]) -> np.ndarray | None:
    """Half-width ``w[dy]`` of each row ``dy = -R..R`` of the disc a closing uses, or None.

    The disc is the set of pixel offsets whose distance, computed as
    :func:`scipy.ndimage.distance_transform_edt` computes it (``sqrt((dy py)^2 + (dx px)^2)``),
    is at most ``radius``. None when an offset outside the disc lies within rounding of an
    offset inside it: only with a clear gap is "some feature within the disc" the same
    decision as "the distance transform at most ``radius``" (the transform finds a nearest
    feature; any feature in the disc is then as near, up to rounding).
    """
    py, px = pixel_mm
    ry, rx = int(math.floor(radius / py)) + 1, int(math.floor(radius / px)) + 1
    dy = np.arange(-ry, ry + 1, dtype=np.float64)[:, None] * py
    dx = np.arange(-rx, rx + 1, dtype=np.float64)[None, :] * px
    sq = dy * dy + dx * dx
    inside = np.sqrt(sq) <= radius
    if inside[0].any() or inside[-1].any() or inside[:, 0].any() or inside[:, -1].any():
        return None  # the window is too small (cannot happen; be safe)
    if not inside.any() or sq[inside].max() * (1 + 1e-9) >= sq[~inside].min():
        return None
    w = np.where(inside.any(axis=1), inside.sum(axis=1) // 2, -1)
    if not np.array_equal(inside, np.abs(np.arange(-rx, rx + 1))[None, :] <= w[:, None]):
        return None  # not one run per row around the centre
    rows = w[1:-1]
    return rows


def _dilate_bits(mask: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Pixels with a pixel of ``mask`` at an offset in the disc of :func:`_disc_rows`.

    On the rows packed 64 pixels to a word: the mask widened along the rows by ``w`` (one
    pixel a step, carrying across words), then each disc row ``dy`` of half-width ``w`` ORs
    row ``y + dy`` of that widening into row ``y``. Exact (it is the union of the shifted
    discs), in a few hundred word-array operations.
    """
    ny, nx = mask.shape
    words = (nx + 63) // 64
    packed = np.zeros((ny, 8 * words), dtype=np.uint8)
    packed[:, : (nx + 7) // 8] = np.packbits(mask, axis=1, bitorder="little")
    cur = packed.view("<u8")
    radius = (len(rows) - 1) // 2
    widened = [cur]
    for _ in range(int(rows.max())):
        up = cur << 1
        up[:, 1:] |= cur[:, :-1] >> 63
        down = cur >> 1
        down[:, :-1] |= cur[:, 1:] << 63
        cur = cur | up | down
        widened.append(cur)
    out = np.zeros_like(cur)
    for i, w in enumerate(rows.tolist()):
        if w < 0:
            continue
        dy = i - radius
        if dy >= 0:
            out[: ny - dy] |= widened[w][dy:]
        else:
            out[-dy:] |= widened[w][: ny + dy]
    return np.unpackbits(out.view(np.uint8), axis=1, count=nx, bitorder="little").view(bool)


def _closing(m: np.ndarray, radius: float, pixel_mm: tuple[float, float]) -> np.ndarray:
    """``skimage.morphology.isotropic_closing(m, radius, spacing=pixel_mm)``, the same pixels.

    Both of skimage's distance transforms are only compared with ``radius``, so each is a
    dilation by the disc of offsets within ``radius`` (:func:`_disc_rows`): the dilation of
    ``m``, then the complement of the dilation of the dilated mask's complement (the
    erosion). skimage's own where that disc is not clear-cut, or where a transform would have
    no feature at all.
    """
    rows = _disc_rows(radius, pixel_mm)
    if rows is None or not m.any():
        from skimage.morphology import isotropic_closing

        return isotropic_closing(m, radius, spacing=pixel_mm)
    dilated = _dilate_bits(m, rows)
    if dilated.all():
        from skimage.morphology import isotropic_erosion

        return isotropic_erosion(dilated, radius, spacing=pixel_mm)
    return ~_dilate_bits(~dilated, rows)


def clean_mask(mask: np.ndarray, *, pixel_mm: tuple[float, float], options: OutlineOptions):
    """The mask after closing, hole filling and island removal (the outline's raster).

    Parameters
    ----------
    mask : (ny, nx) bool
        True = the part.
    pixel_mm : (2,) float [mm]
        Pixel size ``(y, x)`` at print scale.
    options : OutlineOptions

    Returns
    -------
    (ny, nx) bool
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"a slice mask must be 2-D (ny, nx), got shape {m.shape}")
    py, px = (float(v) for v in pixel_mm)
    area_px = py * px
    if options.close_mm > 0:
        pad = int(math.ceil(options.close_mm / min(py, px))) + 1
        padded = np.pad(m, pad)
        padded = _closing(padded, options.close_mm, (py, px))
        m = padded[pad:-pad, pad:-pad]
    if options.min_hole_mm2 > 0:
        m = m | _components_below(~m, options.min_hole_mm2 / area_px, drop_border=True)
    if options.min_area_mm2 > 0:
        m = m & ~_components_below(m, options.min_area_mm2 / area_px, drop_border=False)
    return m


# Marching-squares segments of each square case as skimage's find_contours draws them (the
# default, fully_connected='low'): (from edge, to edge) with edges 0 top, 1 bottom, 2 left,
# 3 right of the square; the saddles 6 and 9 draw a second segment, in _SADDLE.
_SEGMENT = np.array(
    [[0, 0], [0, 2], [3, 0], [3, 2], [2, 1], [0, 1], [3, 0], [3, 1],
     [1, 3], [0, 2], [1, 0], [1, 2], [2, 3], [0, 3], [2, 0], [0, 0]],
    dtype=np.intp,
)  # fmt: skip
_SADDLE = {6: (2, 1), 9: (1, 3)}


def _closed_rings(f: np.ndarray, level: float) -> list[np.ndarray] | None:
    """``skimage.measure.find_contours(f, level)`` when every contour is closed, else None.

    The same marching squares: the same segments, in the same order (square by square in
    raster order), with the same points (``r + (level - a) / (b - a)`` on the edge between
    values ``a`` and ``b``). skimage links the segments one at a time; when the contours are
    closed rings whose points are distinct (each point starts one segment and ends one), its
    result is known in closed form, found here in arrays: the rings come in the order of their
    first segment, and each starts at the end point of its last segment (the one that closed
    it), runs along its segments and repeats its first point. None when that does not hold: a
    contour ends at the image's edge, or a point falls on a pixel centre (a value exactly at
    ``level``), where skimage may join segments differently.
    """
    f = np.ascontiguousarray(f, dtype=np.float64)
    ny, nx = f.shape
    above = (f > level).view(np.uint8)
    h = above[:, :-1] | (above[:, 1:] << 1)
    case = (h[:-1] | (h[1:] << 2)).ravel()  # bits: upper left, upper right, lower left, right
    sq = np.flatnonzero((case - np.uint8(1)) < 14)  # cases 1..14 cross the level
    c = case[sq]
    saddle = (c == 6) | (c == 9)
    n = sq.size + int(np.count_nonzero(saddle))
    if n == 0:
        return []
    first = np.arange(sq.size) + np.cumsum(saddle) - saddle  # each square's first segment
    seg_sq = np.empty(n, dtype=np.intp)
    kinds = np.empty((n, 2), dtype=np.intp)
    seg_sq[first] = sq
    kinds[first] = _SEGMENT[c]
    second = first[saddle] + 1
    seg_sq[second] = sq[saddle]
    kinds[second] = np.where((c[saddle] == 6)[:, None], _SADDLE[6], _SADDLE[9])
    r0, c0 = np.divmod(seg_sq, nx - 1)
    # edge ids: horizontal (r, c)-(r, c + 1) is r (nx - 1) + c, vertical ones follow
    n_h = ny * (nx - 1)
    edge = np.stack(
        [r0 * (nx - 1) + c0, (r0 + 1) * (nx - 1) + c0, n_h + r0 * nx + c0, n_h + r0 * nx + c0 + 1]
    )
    e_from = np.take_along_axis(edge, kinds[:, :1].T, axis=0)[0]
    e_to = np.take_along_axis(edge, kinds[:, 1:].T, axis=0)[0]
    by_from = np.argsort(e_from, kind="stable")
    sorted_from = e_from[by_from]
    if n > 1 and not (np.diff(sorted_from) > 0).all():
        return None
    at = np.minimum(np.searchsorted(sorted_from, e_to), n - 1)
    if not np.array_equal(sorted_from[at], e_to):
        return None  # a contour ends at the image's edge
    nxt = by_from[at]  # the segment that starts where each one ends
    if n > 1 and not (np.diff(np.sort(nxt)) > 0).all():
        return None
    hor = e_from < n_h
    rr = np.where(hor, e_from // (nx - 1), (e_from - n_h) // nx)
    cc = np.where(hor, e_from % (nx - 1), (e_from - n_h) % nx)
    a = f[rr, cc]
    b = np.where(hor, f[rr, np.minimum(cc + 1, nx - 1)], f[np.minimum(rr + 1, ny - 1), cc])
    frac = (level - a) / (b - a)
    y = np.where(hor, rr.astype(np.float64), rr + frac)
    x = np.where(hor, cc + frac, cc.astype(np.float64))
    t, t0 = np.where(hor, x, y), np.where(hor, cc, rr)
    if not ((t > t0) & (t < t0 + 1)).all():
        return None  # a point on a pixel centre: distinct edges, possibly the same point
    # each ring's first and last segment: minimum and maximum index over it, by doubling
    idx = np.arange(n)
    lo, hi, jump = idx, idx, nxt
    while True:
        lo, hi = np.minimum(lo, lo[jump]), np.maximum(hi, hi[jump])
        jump = jump[jump]
        if np.array_equal(lo, lo[nxt]) and np.array_equal(hi, hi[nxt]):
            break
    # steps from each segment to its ring's last one (list ranking, the ring cut after it)
    last = idx == hi
    link = np.where(last, idx, nxt)
    dist = (~last).astype(np.intp)
    while True:
        dist = dist + dist[link]
        nxt_link = link[link]
        if np.array_equal(nxt_link, link):
            break
        link = nxt_link
    order = np.lexsort((-dist, lo))
    pts = np.column_stack([y[order], x[order]])
    ring = lo[order]
    cuts = np.flatnonzero(ring[1:] != ring[:-1]) + 1
    return [np.concatenate([p, p[:1]]) for p in np.split(pts, cuts)]


def trace_contours(f: np.ndarray, level: float) -> list[np.ndarray]:
    """Iso-contours of ``f`` at ``level``: ``skimage.measure.find_contours(f, level)``.

    Parameters
    ----------
    f : (ny, nx) float
    level : float

    Returns
    -------
    list of (n, 2) float64
        ``(row, col)`` points of each contour, exactly as skimage returns them. Closed
        contours (the usual case for a padded slice) are traced in arrays
        (:func:`_closed_rings`); anything else by skimage itself.
    """
    rings = _closed_rings(f, level)
    if rings is None:
        from skimage.measure import find_contours

        rings = find_contours(f, level)
    return rings


def slice_outline(
    mask: np.ndarray,
    *,
    pixel_mm: tuple[float, float],
    origin_mm: tuple[float, float] = (0.0, 0.0),
    options: OutlineOptions | None = None,
    cleaned: bool = False,
):
    """Polygons with holes covering a slice mask.

    Parameters
    ----------
    mask : (ny, nx) bool
        True = the part (bone); indexed ``[y, x]``.
    pixel_mm : (2,) float [mm]
        Pixel size ``(y, x)`` at print scale.
    origin_mm : (2,) float [mm]
        Position ``(y, x)`` of pixel ``[0, 0]``'s centre.
    options : OutlineOptions, optional
    cleaned : bool
        ``mask`` is already :func:`clean_mask` of a slice with these ``options`` (cleaning is
        idempotent: it is traced as it is, the same outline).

    Returns
    -------
    shapely.MultiPolygon
        In ``(x, y)`` mm; empty when nothing is left.
    """
    import shapely
    from scipy import ndimage
    from shapely.geometry import MultiPolygon, Polygon

    options = options or OutlineOptions()
    py, px = (float(v) for v in pixel_mm)
    if not (py > 0 and px > 0):
        raise ValueError(f"pixel size must be positive, got {pixel_mm}")
    oy, ox = (float(v) for v in origin_mm)
    if cleaned:
        m = np.asarray(mask, dtype=bool)
        if m.ndim != 2:
            raise ValueError(f"a slice mask must be 2-D (ny, nx), got shape {m.shape}")
    else:
        m = clean_mask(mask, pixel_mm=(py, px), options=options)
    f = np.pad(m.astype(np.float64), 1)
    if options.smooth_mm > 0:
        f = ndimage.gaussian_filter(f, sigma=(options.smooth_mm / py, options.smooth_mm / px))
    rings = []
    for c in trace_contours(f, 0.5):
        if len(c) < 4:
            continue
        xy = np.column_stack([ox + (c[:, 1] - 1) * px, oy + (c[:, 0] - 1) * py])
        ring = Polygon(xy)
        if options.simplify_mm > 0:
            ring = ring.simplify(options.simplify_mm, preserve_topology=True)
        ring = shapely.make_valid(ring)
        if not ring.is_empty and ring.area > 0:
            rings.append(ring)
    rings.sort(key=lambda r: -r.area)
    region = Polygon()
    for ring in rings:  # even-odd rule: rings from a binary image nest without crossing
        region = region.symmetric_difference(ring)
    polys = [g for g in getattr(region, "geoms", [region]) if isinstance(g, Polygon)]
    polys = [p for p in polys if not p.is_empty and p.area >= max(options.min_area_mm2, 1e-12)]
    polys.sort(key=lambda p: (p.bounds[1], p.bounds[0]))
    return MultiPolygon(polys)
